"""Plot helpers shared by the experiment scripts (non-interactive Agg backend).

The helpers live in :mod:`jaxhydro.io._plotting` (the public :func:`jaxhydro.plot_trajectory`
and :func:`jaxhydro.plot_sweep` and the panel helpers they share); this module selects the
headless backend for the scripts and tests, and re-exports them under the names the scripts
use. Figures are written with :func:`save_figure` (atomic: temp file in the same folder,
then ``os.replace``).
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # headless: scripts and tests never open a window

import matplotlib.pyplot as plt  # noqa: E402, F401 (re-export: scripts build figures with it)

from jaxhydro.io._plotting import (  # noqa: E402, F401 (re-exports)
    finish_axes,
    length_unit,
    new_figure,
    plot_force,
    plot_force_error,
    plot_position,
    plot_position_error,
    plot_pressures,
    plot_series,
    plot_sweep,
    plot_trajectory,
    plot_voltage,
    save_figure,
)
