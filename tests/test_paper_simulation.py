"""The Section V experiment script: outputs, metric wiring and physics claims on a short run.

One 2 s run of ``main`` (two compilations, eight runs, six figures) is shared by the tests;
it takes about 25 s on two busy cores. Metric values are checked against numpy recomputed
from the saved trajectories and against analytic expectations, not against themselves.
"""

import json
import math

import numpy as np
import pytest

import jaxhydro as jh
from experiments import paper_simulation as ps

DURATION = 2.0
METRIC_START = 1.0  # the script's documented metric window starts at 1 s
RUNS = (
    "nominal",
    "cgain_0.6",
    "cgain_1.4",
    "no_friction_compensation",
    "p0_tank",
    "p0_supply",
    "p0_cap_high",
    "p0_rod_high",
)
METRICS = (
    "rms_position_error_m",
    "max_position_error_m",
    "rms_force_error_N",
    "steady_state_error_m",
    "saturation_fraction",
    "control_total_variation_V",
)
FIGURES = (
    "force_tracking.png",
    "position_tracking.png",
    "control_voltage.png",
    "friction_compensation.png",
    "cgain_robustness.png",
    "initial_pressures.png",
)


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper_simulation")
    rc = ps.main(
        [
            "--axis",
            "bucket",
            "--duration",
            str(DURATION),
            "--out",
            str(out),
            "--save-trajectories",
            "--no-progress",
        ]
    )
    summary = json.loads((out / "metrics.json").read_text())
    with np.load(out / "trajectories.npz") as data:
        traj = {k: data[k] for k in data.files}
    return rc, out, summary, traj


def _run(traj, name):
    return {k.split("__", 1)[1]: v for k, v in traj.items() if k.startswith(f"{name}__")}


def test_every_output_written(experiment):
    rc, out, _, _ = experiment
    assert rc == 0
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
        assert len(data) > 10_000, name  # a drawn figure, not an empty canvas
    assert (out / "metrics.md").read_text().count("\n| ") >= len(RUNS)
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]  # atomic writes


def test_metrics_complete_and_finite(experiment):
    _, out, summary, _ = experiment
    assert set(summary["runs"]) == set(RUNS)
    for name in RUNS:
        entry = summary["runs"][name]
        assert entry["status"] == "ok", name
        for key in (*METRICS, "rms_ratio_vs_nominal"):
            assert isinstance(entry[key], float) and math.isfinite(entry[key]), (name, key)
    for key in (
        "cgain_0.6_rms_ratio_vs_nominal",
        "cgain_1.4_rms_ratio_vs_nominal",
        "friction_off_on_rms_ratio",
    ):
        assert math.isfinite(summary["ratios"][key]), key
    assert set(summary["gains"]) == set(jh.control.GAIN_NAMES)
    assert summary["sliding_condition_eq19"]["K"] == summary["gains"]["K"]
    md = (out / "metrics.md").read_text()
    for name in RUNS:
        assert f"| {name} |" in md


def test_metrics_agree_with_trajectories(experiment):
    # The streaming metrics of the library, recomputed with numpy from the saved samples.
    _, _, summary, traj = experiment
    nominal_rms = None
    for name in RUNS:
        r = _run(traj, name)
        after = r["t"] >= METRIC_START
        e = (r["position"] - r["reference"])[after]
        ef = (r["force"] - r["force_desired"])[after]
        m = summary["runs"][name]
        np.testing.assert_allclose(m["rms_position_error_m"], np.sqrt(np.mean(e**2)), rtol=1e-9)
        np.testing.assert_allclose(m["max_position_error_m"], np.max(np.abs(e)), rtol=1e-12)
        np.testing.assert_allclose(m["rms_force_error_N"], np.sqrt(np.mean(ef**2)), rtol=1e-9)
        e0 = np.abs(r["position"] - r["reference"])[~after]
        np.testing.assert_allclose(m["max_position_error_first_second_m"], e0.max(), rtol=1e-12)
        if name == "nominal":
            nominal_rms = np.sqrt(np.mean(e**2))
        np.testing.assert_allclose(
            m["rms_ratio_vs_nominal"], np.sqrt(np.mean(e**2)) / nominal_rms, rtol=1e-9
        )


def test_reference_is_the_paper_sinusoid(experiment):
    _, _, _, traj = experiment
    stroke = float(jh.load_axis("bucket").stroke)
    r = _run(traj, "nominal")
    assert r["t"].shape == (round(DURATION / 0.002),)
    np.testing.assert_allclose(np.diff(r["t"]), 0.002, rtol=1e-9)
    expected = stroke / 2 + 0.4 * stroke * np.sin(0.1 * np.pi * r["t"])
    np.testing.assert_allclose(r["reference"], expected, rtol=0, atol=1e-12)


def test_nominal_tracks_force_and_position(experiment):
    _, _, summary, traj = experiment
    m = summary["runs"]["nominal"]
    assert m["rms_position_error_m"] <= 1e-3  # the 1 mm requirement
    r = _run(traj, "nominal")
    force_span = np.ptp(r["force_desired"][r["t"] >= METRIC_START])
    assert m["rms_force_error_N"] < 0.01 * force_span
    assert summary["sliding_condition_eq19"]["satisfied"]


def test_friction_off_error_is_coulomb_over_stiffness(experiment):
    # Without compensation eq. 21 leaves the Coulomb friction F_c to the position loop:
    # with F = F_d, m e'' + k_v e' + k_p e = -F_c sign(v), so while extending (v > 0, as in
    # 1 s <= t <= 2 s) the error settles to -F_c / k_p (the piston lags the reference).
    _, _, summary, traj = experiment
    plant = jh.load_axis("bucket")
    expected = -float(plant.coulomb_friction) / summary["gains"]["k_p"]
    r = _run(traj, "no_friction_compensation")
    e = (r["position"] - r["reference"])[r["t"] >= METRIC_START]
    np.testing.assert_allclose(np.mean(e), expected, rtol=0.05)
    off = summary["runs"]["no_friction_compensation"]["rms_position_error_m"]
    on = summary["runs"]["nominal"]["rms_position_error_m"]
    assert off > 10 * on
    assert summary["ratios"]["friction_off_on_rms_ratio"] > 10


def test_initial_pressures_transient_then_no_degradation(experiment):
    _, _, summary, _ = experiment
    nominal = summary["runs"]["nominal"]["rms_position_error_m"]
    for name in ("p0_tank", "p0_supply", "p0_cap_high", "p0_rod_high"):
        m = summary["runs"][name]
        # The start transient is visible, and has died out when the metric window opens.
        assert m["max_position_error_first_second_m"] > 10 * m["max_position_error_m"], name
        assert m["rms_position_error_m"] < 1.1 * nominal, name


def test_cgain_mismatch_degrades_tracking(experiment):
    _, _, summary, traj = experiment
    nominal = summary["runs"]["nominal"]["rms_position_error_m"]
    for s in ("0.6", "1.4"):
        assert summary["runs"][f"cgain_{s}"]["rms_position_error_m"] > nominal
    # The controller's model is nominal in every run, so with the true C_gain lowered the
    # valve must open further for the same force rate.
    t = _run(traj, "nominal")["t"]
    after = t >= METRIC_START
    u_nom = np.abs(_run(traj, "nominal")["u"][after]).mean()
    assert np.abs(_run(traj, "cgain_0.6")["u"][after]).mean() > u_nom
    assert np.abs(_run(traj, "cgain_1.4")["u"][after]).mean() < u_nom


@pytest.mark.parametrize("ratio", [0.6, 1.4])
def test_cgain_force_error_matches_boundary_layer_balance(experiment, ratio):
    # Why the C_gain runs err by millimetres: inside the boundary layer eq. 20 gives, with the
    # true C_gain = r C_hat and a matched A (same beta, C_ip),
    #   S' = (r - 1)(F_d' - A_hat) - r K tanh(S / phi),
    # so the quasi-steady force error is S = phi artanh((1 - 1/r)(F_d' - A_hat) / K), where
    # A_hat ~ -beta (A1^2/V1 + A2^2/V2) v is the hydraulic damping that eq. 20 cancels. The
    # position loop then turns it into e = S / k_p. A_hat is recomputed here from the plant.
    _, _, summary, traj = experiment
    plant = jh.load_axis("bucket")
    g = summary["gains"]
    r = _run(traj, f"cgain_{ratio:g}")
    late = r["t"] >= 1.5  # well after the start transient (force-loop time constant ~10 ms)
    y, v, p1, p2 = (r[k][late] for k in ("position", "velocity", "p_cap", "p_rod"))
    a1, a2, beta = float(plant.area_cap), float(plant.area_rod), float(plant.bulk_modulus)
    v1 = float(plant.dead_volume_cap) + a1 * y
    v2 = float(plant.dead_volume_rod) + a2 * (float(plant.stroke) - y)
    a_hat = -beta * (a1**2 / v1 + a2**2 / v2) * v - beta * float(plant.leakage) * (p1 - p2) * (
        a1 / v1 + a2 / v2
    )
    expected = g["phi"] * np.arctanh(
        (1 - 1 / ratio) * (r["force_desired_rate"][late] - a_hat) / g["K"]
    )
    force_error = (r["force"] - r["force_desired"])[late]
    np.testing.assert_allclose(force_error, expected, rtol=0.01)
    position_error = (r["position"] - r["reference"])[late]
    np.testing.assert_allclose(position_error, force_error / g["k_p"], rtol=0.05)


def test_gains_file_is_read(tmp_path):
    values = {k: float(i + 1) for i, k in enumerate(jh.control.GAIN_NAMES)}
    path = tmp_path / "gains.json"
    path.write_text(json.dumps(values))
    gains = ps._load_gains(ps._parser(), path)
    assert jh.control.gains_to_dict(gains) == values


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "file not found"),
        ("{not json", "not valid JSON"),
        ("[1, 2]", "expected a JSON object"),
        ('{"K": 1.0}', "missing field"),
    ],
)
def test_bad_gains_file_is_a_clear_error(tmp_path, capsys, content, message):
    path = tmp_path / "gains.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(SystemExit) as err:
        ps.main(["--gains", str(path), "--out", str(tmp_path / "out")])
    assert err.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("duration", ["1.0", "0", "nan", "-3"])
def test_bad_duration_is_a_clear_error(tmp_path, capsys, duration):
    with pytest.raises(SystemExit) as err:
        ps.main(["--duration", duration, "--out", str(tmp_path)])
    assert err.value.code == 2
    assert "--duration" in capsys.readouterr().err


def test_ratios_are_explained_with_absolute_values(experiment):
    _, _, summary, _ = experiment
    lines = ps.ratio_lines(summary)
    nominal_um = summary["runs"]["nominal"]["rms_position_error_m"] * 1e6
    cgain = next(line for line in lines if line.startswith("true C_gain = 0.6"))
    r = summary["runs"]["cgain_0.6"]
    assert f"{r['rms_position_error_m'] * 1e6:.4g} um" in cgain
    assert f"{r['rms_ratio_vs_nominal']:.4g} x the nominal run's {nominal_um:.4g} um" in cgain
    assert "ratio = this run's RMS error / the nominal run's" in cgain
    target = next(line for line in lines if line.startswith("C_gain +-40 % target"))
    assert ("not met" in target) != summary["checks"]["cgain_within_target"]


def test_default_output_directory_and_help():
    args = ps._parser().parse_args([])
    assert args.out is None and not args.overwrite  # default runs/paper_simulation/<axis>
    text = ps._parser().format_help()
    assert "runs/paper_simulation/<axis>" in text and "(default:" in text


def test_trajectory_csv_per_run(experiment):
    _, out, _, traj = experiment
    for name in RUNS:
        path = out / f"trajectory_{name}.csv"
        header = path.read_text().split("\n", 1)[0].split(",")
        assert header[:2] == ["t [s]", "position [m]"]
        data = np.loadtxt(path, delimiter=",", skiprows=1)
        np.testing.assert_array_equal(data[:, 1], _run(traj, name)["position"])
