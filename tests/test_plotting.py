"""Public plotting and export: jh.plot_trajectory, jh.plot_sweep, Trajectory.to_dict/to_csv.

One short simulation (0.2 s) is shared; the plots are checked through the data of the lines
they draw, not by looking at pixels.
"""

from __future__ import annotations

import subprocess
import sys

import jax
import matplotlib
import numpy as np
import pytest

import jaxhydro as jh
from jaxhydro.io._files import read_samples_csv

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402

jax.config.update("jax_enable_x64", True)

PLANT = jh.load_axis("bucket")


@pytest.fixture(scope="module")
def traj():
    opts = jh.SimulationOptions(duration=0.2, metric_start=0.1)
    return jax.jit(lambda p, g: jh.simulate(p, g, options=opts))(
        PLANT, jh.design_gains(PLANT)
    ).trajectory


def test_import_jaxhydro_does_not_import_matplotlib():
    code = "import sys, jaxhydro; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_to_dict_holds_every_field_in_si(traj):
    d = traj.to_dict()
    assert list(d) == list(jh.Trajectory.UNITS)
    n = np.shape(traj.t)[0]
    for name, value in d.items():
        assert isinstance(value, np.ndarray) and value.shape == (n,), name
    np.testing.assert_array_equal(d["position"], np.asarray(traj.position))


def test_to_csv_round_trips_with_units(traj, tmp_path):
    path = tmp_path / "run.csv"
    traj.to_csv(path)
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    assert header[0] == "t [s]" and "position [m]" in header and "p_cap [Pa]" in header
    assert "force_desired_rate [N/s]" in header and "u [V]" in header
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    assert data.shape == (np.shape(traj.t)[0], len(header))
    for i, name in enumerate(jh.Trajectory.UNITS):
        np.testing.assert_array_equal(data[:, i], np.asarray(getattr(traj, name)), err_msg=name)
    assert (path.stat().st_mode & 0o777) == 0o644
    # The recorded-reference reader takes the t and position columns back.
    ref = tmp_path / "ref.csv"
    ref.write_text(
        "t [s],y [m]\n"
        + "\n".join(f"{t:.17g},{y:.17g}" for t, y in zip(data[:, 0], data[:, 1], strict=True))
    )
    _, y = read_samples_csv(ref, (("t", "s"), ("y", "m")))
    np.testing.assert_array_equal(y, np.asarray(traj.position))


def test_to_csv_refuses_a_batch(traj, tmp_path):
    batch = jax.tree.map(lambda x: np.stack([x, x]), traj)
    with pytest.raises(ValueError, match="one run"):
        batch.to_csv(tmp_path / "x.csv")


def test_plot_trajectory_panels_hold_the_data(traj):
    fig = jh.plot_trajectory(traj, max_voltage=float(PLANT.max_voltage), title="bucket")
    axes = fig.axes
    assert len(axes) == 4
    position = {line.get_label(): line for line in axes[0].get_lines()}
    np.testing.assert_allclose(position["y"].get_ydata(), np.asarray(traj.position) * 1e3)
    np.testing.assert_allclose(
        position["reference $y_d$"].get_ydata(), np.asarray(traj.reference) * 1e3
    )
    force = {line.get_label(): line for line in axes[1].get_lines()}
    np.testing.assert_allclose(force["$F_d$"].get_ydata(), np.asarray(traj.force_desired) * 1e-3)
    assert "pressure [MPa]" in axes[3].get_ylabel() and axes[3].get_xlabel() == "time [s]"
    plt.close(fig)


def test_plot_trajectory_on_given_axes_and_several_runs(traj):
    fig, axes = plt.subplots(2, 1)
    runs = {"a": traj, "b": jax.tree.map(lambda x: x * 1.0, traj)}
    out = jh.plot_trajectory(runs, axes, panels=("position", "valve"))
    assert out is fig
    labels = [line.get_label() for line in axes[0].get_lines()]
    assert "y (a)" in labels and "y (b)" in labels
    with pytest.raises(ValueError, match="ax: 2 axes given for 4 panels"):
        jh.plot_trajectory(traj, axes)
    with pytest.raises(ValueError, match="panels"):
        jh.plot_trajectory(traj, panels=("speed",))
    plt.close(fig)


def _sweep(values, status):
    n = len(values)
    metrics = jh.loop.Metrics(
        **{k: np.full(n, 1.0) for k in jh.loop.METRIC_NAMES if k != "rms_position_error_m"},
        rms_position_error_m=np.asarray(values, float),
    )
    return jh.SweepResult(metrics, np.asarray(status, np.int32))


def test_plot_sweep_histogram_and_cdf_of_successful_samples():
    result = _sweep([1e-3, 2e-3, 4e-3, np.nan], [0, 0, 0, 0])  # the NaN sample failed
    fig = jh.plot_sweep(result, nominal=1.5e-3)
    hist, cdf = fig.axes
    assert sum(p.get_height() for p in hist.patches) == 3
    line = cdf.get_lines()[0]
    np.testing.assert_allclose(line.get_xdata(), [1.0, 2.0, 4.0])  # in mm
    np.testing.assert_allclose(line.get_ydata(), [1 / 3, 2 / 3, 1.0])
    assert hist.get_xscale() == "log" and "[mm]" in hist.get_xlabel()
    assert "3 ok, 1 failed" in [t.get_text() for t in hist.get_legend().get_texts()]
    plt.close(fig)
    fig = jh.plot_sweep({"a": result, "b": _sweep([3e-3], [1])}, metric="rms_position_error_m")
    assert len(fig.axes[1].get_lines()) == 1  # "b" has no successful sample
    plt.close(fig)
    with pytest.raises(ValueError, match="metric"):
        jh.plot_sweep(result, metric="speed")
