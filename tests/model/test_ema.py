"""The EMA's own in-place update against diffusers' EMAModel.step, whose warm-up schedule it keeps."""
import torch
from diffusers.training_utils import EMAModel
from torch import nn

from omp_bench.model.ema import EMA


def _net():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(6, 32), nn.Mish(), nn.Linear(32, 3))
    net[2].bias.requires_grad_(False)  # a frozen tensor is copied, not averaged
    return net


def test_ema_step_equals_diffusers_emamodel_to_rounding_with_its_schedule():
    net = _net()
    ours = EMA(net, power=0.75, max_value=0.9999)
    ref = EMAModel(net.parameters(), decay=0.9999, min_decay=0.0, update_after_step=0, use_ema_warmup=True,
                   inv_gamma=1.0, power=0.75)
    g = torch.Generator().manual_seed(1)
    for _ in range(30):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn(p.shape, generator=g) * 0.1)
        ours.step(net)
        ref.step(net.parameters())
        assert ours._shadow.cur_decay_value == ref.cur_decay_value
    assert ours._shadow.optimization_step == ref.optimization_step == 30
    for s, r, p in zip(ours._shadow.shadow_params, ref.shadow_params, net.parameters()):
        torch.testing.assert_close(s, r, rtol=0, atol=1e-6)
        assert not torch.equal(s, p) or not p.requires_grad  # averaged, not copied
    assert torch.equal(ours._shadow.shadow_params[-1], net[2].bias)


def test_the_evaluated_model_is_the_one_copy_of_the_average():
    """One copy of the weights, as DP3 keeps: the shadow is the evaluated model's own storage, averaged in place,
    and a shadow from elsewhere (a checkpoint, EMAModel) is copied into it, not kept beside it."""
    net = _net()
    ema = EMA(net)
    ref = EMAModel(net.parameters(), decay=0.9999, min_decay=0.0, update_after_step=0, use_ema_warmup=True,
                   inv_gamma=1.0, power=0.75)
    storage = [p.untyped_storage().data_ptr() for p in ema.model.parameters()]
    assert len(set(storage + [p.untyped_storage().data_ptr() for p in net.parameters()])) == 2 * len(storage)
    for _ in range(3):
        with torch.no_grad():
            net[0].weight.mul_(1.5)
        ema.step(net)
        ref.step(net.parameters())
    assert [s.untyped_storage().data_ptr() for s in ema.state_dict()["shadow_params"]] == storage
    for p, r in zip(ema.sync(net).parameters(), ref.shadow_params):
        torch.testing.assert_close(p, r, rtol=0, atol=1e-6)
    again = EMA(_net())
    again.load_state_dict(ref.state_dict())
    assert [p.untyped_storage().data_ptr() for p in again.model.parameters()] == \
        [s.untyped_storage().data_ptr() for s in again.state_dict()["shadow_params"]]
    assert all(torch.equal(p, r) for p, r in zip(again.model.parameters(), ref.shadow_params))


def test_ema_state_round_trips_through_its_state_dict():
    net = _net()
    ema = EMA(net)
    for _ in range(3):
        ema.step(net)
    again = EMA(_net())
    again.load_state_dict(ema.state_dict())
    assert again._shadow.optimization_step == 3
    for a, b in zip(again._shadow.shadow_params, ema._shadow.shadow_params):
        assert torch.equal(a, b)


def test_ema_state_dict_is_emamodels_both_ways():
    """Checkpoints hold the EMA's state dict: ours and EMAModel's have the same keys and load into each other."""
    net = _net()
    ours = EMA(net, power=0.75, max_value=0.9999)
    ref = EMAModel(net.parameters(), decay=0.9999, min_decay=0.0, update_after_step=0, use_ema_warmup=True,
                   inv_gamma=1.0, power=0.75)
    for _ in range(4):
        ours.step(net)
        ref.step(net.parameters())
    assert {k: v for k, v in ours.state_dict().items() if k != "shadow_params"} == \
        {k: v for k, v in ref.state_dict().items() if k != "shadow_params"}
    again = EMA(_net())
    again.load_state_dict(ref.state_dict())
    assert again._shadow.optimization_step == 4
    ref.load_state_dict(ours.state_dict())
    assert ref.optimization_step == 4 and len(ref.shadow_params) == len(list(net.parameters()))


def test_training_does_not_import_diffusers():
    """Importing diffusers.training_utils or .optimization costs every worker process that trains about 1.5 s of
    CPU (scipy.stats, its model zoo): the EMA and the cosine schedule are written out instead. Only DP3's own
    DDIMScheduler (baselines/dp3.py) imports diffusers."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    found = []
    for path in sorted((root / "omp_bench").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            found += [str(path.relative_to(root)) for n in names if n.split(".")[0] == "diffusers"]
    assert not found, found
