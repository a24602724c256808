"""Files, logs, plots and command-line helpers: atomic writes, the log CSV format, trajectory and
sweep plots, the CPU and compilation-cache set-up.
"""

from ._cache import configure_compilation_cache as configure_compilation_cache
from ._cpu import configure_cpu as configure_cpu
from ._logs import Log as Log
from ._logs import read_log_csv as read_log_csv
from ._logs import read_log_units as read_log_units
from ._logs import validate_log as validate_log
from ._logs import write_log_csv as write_log_csv
from ._plotting import plot_sweep as plot_sweep
from ._plotting import plot_trajectory as plot_trajectory

__all__ = [
    "configure_compilation_cache",
    "configure_cpu",
    "Log",
    "plot_sweep",
    "plot_trajectory",
    "read_log_csv",
    "read_log_units",
    "validate_log",
    "write_log_csv",
]
