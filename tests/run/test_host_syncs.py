"""At most one host wait per training step, for every method (issue 20 item 3), counted on the `meta` device, the
CUDA stand-in: a read of a device value or a blocking copy to the device is an aten call there too."""
import pytest
import torch

from omp_bench.bench.host_syncs import HostSyncs, step_syncs
from omp_bench.methods import registry


def test_the_counter_sees_each_kind_of_wait_and_not_an_asynchronous_copy():
    x = torch.ones(4, device="meta")
    with HostSyncs() as syncs:
        x.sum().item()
        bool(x[0] > 0)
        (x > 0).nonzero()
        x.tolist()
        torch.equal(x, x)
        torch.ones(4).to("meta")
        torch.ones(4).to("meta", non_blocking=True)
        torch.ones(4).sum().item()  # on the host: nothing waits
    assert syncs.events == ["item", "item", "nonzero", "to host", "equal", "blocking copy to device"]


@pytest.mark.parametrize("method", registry.names())
def test_a_steady_state_training_step_waits_for_the_device_at_most_once(method):
    """The sampler's batch and train_step: the loss, gradient norm and logged terms are read in one transfer (the
    finite check's); before, 4-9 waits: each term's .item(), the check, float(grad_norm), DDE's moving.any() and
    nonzero, the sampler's pageable copy of its indices."""
    counted = step_syncs(method)
    assert counted.per_step <= 1, counted


def test_dp3_samples_without_a_copy_to_the_device_per_denoising_step(tiny_unet):
    """The timesteps go to the device once per call (they went once per step: 10 blocking copies), with the
    same actions as the per-step copies gave on fixed seeds."""
    spec = registry.get("dp3")
    objective = spec.build(spec.objective_settings({}))
    net = tiny_unet(uses_r=False)
    noise, cond = torch.randn(3, 4, 4, generator=torch.Generator().manual_seed(1)), torch.zeros(3, 2)
    with torch.no_grad():  # the loop as it was: each step's timestep copied to the device where it is used
        sched = objective.scheduler
        sched.set_timesteps(objective.settings.inference_steps)
        z = noise
        for k in sched.timesteps:
            z = sched.step(net(z, k.to(z.device).expand(z.shape[0]), cond), k, z).prev_sample
    assert torch.equal(objective.sample(net, noise, cond), z)

    meta_net = tiny_unet(uses_r=False).to("meta")
    objective.sample(meta_net, noise.to("meta"), cond.to("meta"))  # the schedule's constants move here, once
    with HostSyncs() as syncs:
        objective.sample(meta_net, noise.to("meta", non_blocking=True), cond.to("meta", non_blocking=True))
    assert syncs.events == []
