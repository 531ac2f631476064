"""The paper's preliminary experiments: gradient starvation of a 2-D vector and the sum-of-sines magnitude response."""
import json
import math
import sys

import pytest
import torch

from omp_bench.core.errors import UserError
from omp_bench.prelim import spectral
from omp_bench.prelim import spectral_flowtime as flowtime
from omp_bench.prelim import starvation


@pytest.fixture(scope="module")
def starved():
    """The default experiment (the paper's 1,000 steps): about two seconds."""
    result = starvation.run(starvation.StarvationSettings())
    return {(c["loss"], c["magnitude"]): c for c in result["cases"]}


def test_mse_starves_the_small_target(starved):
    """Paper Sec. 4.2.2: with MSE the 0.01 target collapses the magnitude before the direction turns."""
    hi, lo = starved[("mse", 1.0)], starved[("mse", 0.01)]
    assert lo["median_starvation_ratio"] > 10
    assert hi["median_starvation_ratio"] < 1
    assert lo["median_steps_to_threshold"] > 2 * hi["median_steps_to_threshold"]
    # both converge eventually: the lag is a rate, not a failure
    assert lo["final_angle_deg"] < 1 and hi["final_angle_deg"] < 1


def test_directional_alignment_removes_the_starvation(starved):
    mse, da = starved[("mse", 0.01)], starved[("mse+da", 0.01)]
    assert da["median_starvation_ratio"] < 2 < mse["median_starvation_ratio"]
    assert da["median_steps_to_threshold"] < mse["median_steps_to_threshold"] / 2
    # with rho* = 1 DA still helps a little and never hurts
    assert starved[("mse+da", 1.0)]["median_steps_to_threshold"] <= starved[("mse", 1.0)]["median_steps_to_threshold"]


def test_starvation_ratio_on_hand_made_paths():
    # pure shrinking: the angle never moves -> inf; pure rotation: the magnitude never moves -> 0
    rho = torch.tensor([[1.0, 1.0], [0.5, 1.0]])
    alpha = torch.tensor([[90.0, 90.0], [90.0, 45.0]])
    assert starvation.starvation_ratio(rho, alpha, 1) == [math.inf, 0.0]
    # half the magnitude and half the angle removed: ratio 1
    assert starvation.starvation_ratio(torch.tensor([[2.0], [1.0]]), torch.tensor([[60.0], [30.0]]), 1) == [1.0]
    assert starvation.steps_to(torch.tensor([[30.0, 3.0], [4.0, 2.0]]), 5.0) == [1, 0]
    assert starvation.steps_to(torch.tensor([[30.0], [10.0]]), 5.0) == [None]


def test_starvation_settings_are_checked():
    with pytest.raises(UserError, match="optimizer 'rmsprop'"):
        starvation.run(starvation.StarvationSettings(optimizer="rmsprop"))
    with pytest.raises(UserError, match="window"):
        starvation.run(starvation.StarvationSettings(steps=50, window=100))


def test_response_measures_gain_and_phase():
    s = spectral.SpectralSettings()
    x, _ = spectral.trajectories(torch.rand(8, 4) * 6.28, s)
    half = spectral.response(0.5 * x, x, s.freqs)
    assert all(abs(half["H"][f] - 0.5) < 1e-6 and abs(half["coherent"][f] - 0.5) < 1e-6 for f in s.freqs)
    flipped = spectral.response(-x, x, s.freqs)  # every phase off by pi: the paper's |H| cannot see it
    assert all(abs(flipped["H"][f] - 1) < 1e-6 and abs(flipped["coherent"][f] + 1) < 1e-6 for f in s.freqs)
    assert abs(flipped["rel_error"] - 2) < 1e-5


def test_trajectory_has_energy_only_at_the_chosen_frequencies():
    s = spectral.SpectralSettings()
    x, cond = spectral.trajectories(torch.rand(3, 4) * 6.28, s)
    spec = torch.fft.rfft(x[..., 0].double(), dim=1).abs()
    assert cond.shape == (3, 8)
    assert torch.allclose(spec[:, list(s.freqs)], torch.full((3, 4), s.amplitude * s.horizon / 2, dtype=spec.dtype))
    others = [k for k in range(spec.shape[1]) if k not in s.freqs]
    assert spec[:, others].max() < 1e-4  # float32 rounding; the chosen bins hold 4.0


def test_vanilla_flow_learns_low_frequencies_first():
    """A real (tiny) training run: after 300 steps the 1 Hz component is learnt and the 8 Hz one is not yet (the
    network's own spectral bias, the same for every objective), and the vanilla policy never looks at r."""
    s = spectral.SpectralSettings(methods=("flow",), budgets=(300,), eval_conditions=32)
    r = spectral.run(s)["methods"]["flow"]["budgets"][300]
    assert r["H"][1] > 0.6
    assert r["coherent"][1] > 0.6 > r["coherent"][8]


def test_spectral_settings_are_checked():
    for bad, match in ((dict(time_embed="fourier"), "time_embed 'fourier'"), (dict(methods=("ddpm",)), "'ddpm'"),
                       (dict(budgets=(100, 50)), "budgets"), (dict(freqs=(1, 16)), "frequencies")):
        with pytest.raises(UserError, match=match):
            spectral.SpectralSettings(**bad).validate()


def test_cli_writes_tables_and_figures(tmp_path):
    from typer.testing import CliRunner

    from omp_bench.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["prelim", "spectral", "--out", str(tmp_path), "--budgets", "3,6", "--batch", "4",
                              "--hidden", "16"])
    assert res.exit_code == 0, res.output
    for name in ("spectral.md", "spectral.json", "prelim-spectral.png", "prelim-spectral.pdf"):
        assert (tmp_path / name).stat().st_size > 0, name
    md = (tmp_path / "spectral.md").read_text()
    assert "OMP (1 step)" in md and "1 Hz 0.85" in md and "At 6 steps" in md
    data = json.loads((tmp_path / "spectral.json").read_text())
    assert set(data["methods"]) == {"flow", "meanflow", "omp"}
    assert set(data["methods"]["omp"]["budgets"]) == {"3", "6"}

    res = runner.invoke(app, ["prelim", "starvation", "--out", str(tmp_path), "--steps", "60", "--window", "20"])
    assert res.exit_code == 0, res.output
    for name in ("starvation.md", "starvation.json", "prelim-starvation.png", "prelim-starvation.pdf"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert "| MSE + DA | 0.01 |" in (tmp_path / "starvation.md").read_text()


def test_cli_bad_value_is_a_one_line_error(monkeypatch, capsys, tmp_path):
    from omp_bench import cli

    monkeypatch.setattr(sys, "argv", ["omp-bench", "prelim", "spectral", "--out", str(tmp_path),
                                      "--time-embed", "fourier"])
    with pytest.raises(SystemExit) as exc:
        cli.main()
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "fourier" in err and "sinusoidal" in err and "Traceback" not in err
    monkeypatch.setattr(sys, "argv", ["omp-bench", "prelim", "starvation", "--magnitudes", "1,x"])
    with pytest.raises(SystemExit) as exc:
        cli.main()
    assert exc.value.code == 2


def test_cli_defaults_are_the_settings_defaults():
    """The commands repeat the defaults (the CLI does not import torch to read them): they must not drift."""
    import inspect

    from omp_bench import cli

    pairs = ((cli.prelim_spectral, spectral.SpectralSettings(), {"methods_": "methods", "budgets": "budgets"}),
             (cli.prelim_spectral, flowtime.FlowTimeSettings(), {"methods_": "methods", "budgets": "budgets"}),
             (cli.prelim_starvation, starvation.StarvationSettings(), {"threshold": "threshold_deg"}))
    for command, settings, renames in pairs:
        checked = 0
        for name, param in inspect.signature(command).parameters.items():
            field = renames.get(name, name)
            if not hasattr(settings, field):
                continue
            default = param.default.default
            if default is None:  # None: each variant's own default is used
                continue
            expected = getattr(settings, field)
            if isinstance(expected, tuple):
                default = tuple(type(expected[0])(v) for v in default.split(","))
            assert default == expected, (command.__name__, name)
            checked += 1
        assert checked >= 4


def test_spectral_result_round_trips_through_json(tmp_path):
    s = spectral.SpectralSettings(methods=("flow", "omp"), budgets=(2,), batch=4, hidden=8, eval_conditions=4)
    result = spectral.run(s)
    spectral.write(result, tmp_path, "t")
    again = spectral.load(tmp_path / "t.json")
    assert spectral.markdown(again) == (tmp_path / "t.md").read_text()


def test_flow_time_target_is_the_exact_running_average_of_the_sines():
    s = flowtime.FlowTimeSettings()
    g = torch.Generator().manual_seed(0)
    phases, r, t = flowtime.draw(16, s, g)
    phases, r, t = phases.double(), r.double(), t.double()
    taus = r[:, None] + (t - r)[:, None] * torch.linspace(0, 1, 4001, dtype=torch.float64)[None]
    v = torch.stack([flowtime.velocity(taus[:, k], phases, s) for k in range(taus.shape[1])], dim=1)
    numeric = torch.trapezoid(v, taus, dim=1) / (t - r)
    assert torch.allclose(flowtime.average_velocity(r, t, phases, s), numeric, atol=1e-6)
    # where the interval closes, the average is the velocity itself
    assert torch.allclose(flowtime.average_velocity(t, t, phases, s), flowtime.velocity(t, phases, s))


def test_inverse_transform_of_the_exact_average_recovers_the_velocity():
    """u + (t - r) du/dt of the true u(0, t) is v(t) (the MeanFlow identity): a network that learnt u exactly is
    scored 1.0 at every frequency, and one that learnt v in u's place is not."""
    s = flowtime.FlowTimeSettings()
    phases = torch.rand(8, len(s.freqs), dtype=torch.float64) * 6.28
    t = (torch.arange(s.grid, dtype=torch.float64) / s.grid).repeat(8)
    rep = phases.repeat_interleave(s.grid, dim=0)
    v = flowtime.velocity(t, rep, s).reshape(8, s.grid, 1)
    exact = lambda r_, t_, ph: flowtime.average_velocity(r_, t_, ph, s)  # noqa: E731
    recovered = flowtime.implied_velocity("meanflow", exact, t, rep).reshape(v.shape)
    assert torch.allclose(recovered, v, atol=1e-6)
    wrong = lambda r_, t_, ph: flowtime.velocity(t_, ph, s)  # noqa: E731
    scored = spectral.response(flowtime.implied_velocity("meanflow", wrong, t, rep).reshape(v.shape), v, s.freqs)
    assert scored["rel_error"] > 0.5


def test_flow_time_target_power_falls_with_frequency_and_its_bound_is_the_papers_1_over_64():
    p = flowtime.target_power_ratio(flowtime.FlowTimeSettings(target_samples=20_000))
    assert p["envelope"][8] / p["envelope"][1] == pytest.approx(1 / 64)
    for key in ("spectrum", "drawn"):
        values = [p[key][f] for f in (1, 2, 4, 8)]
        assert values == sorted(values, reverse=True) and values[0] < 1, key


def test_cli_flow_time_variant_writes_its_report(tmp_path):
    from typer.testing import CliRunner

    from omp_bench.cli import app

    res = CliRunner().invoke(app, ["prelim", "spectral", "--variant", "flow-time", "--out", str(tmp_path),
                                   "--budgets", "3,6", "--batch", "8", "--hidden", "16"])
    assert res.exit_code == 0, res.output
    md = (tmp_path / "spectral-flow-time.md").read_text()
    assert "(1/64)" in md and "inverse transform" in md and "At 6 steps" in md
    assert set(json.loads((tmp_path / "spectral-flow-time.json").read_text())["methods"]) == {"flow", "meanflow"}
    assert (tmp_path / "prelim-spectral-flow-time.png").stat().st_size > 0
    with pytest.raises(UserError, match="allowed: flow, meanflow"):
        flowtime.FlowTimeSettings(methods=("omp",)).validate()
