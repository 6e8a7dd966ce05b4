"""Compatibility shim: parameter sweeps live in :mod:`warp_organs.studies.sweep` (``sweep``,
``SweepResult``, ``load_sweep_toml``, ``sweep_cli``) with the plan in ``studies.sweep_plan``,
the workers and executors in ``studies.sweep_exec`` and the row files and tables in
``studies.sweep_table``. Every name the old module defined stays importable from
``warp_organs.sweep``; replacing ``_PoolRunner``, ``_DaskRunner`` or ``sweep`` on this module
(``monkeypatch``) still reaches the sweep (see :func:`warp_organs.studies.sweep._shim_name`)."""

from .studies.sweep import (  # noqa: F401
    SweepResult,
    __all__,
    _flatten,
    load_sweep_toml,
    sweep,
    sweep_cli,
)
from .studies.sweep_exec import (  # noqa: F401
    _GPU_ENV,
    _PROCESS_LOCK,
    _WORKER_ENV,
    _DaskRunner,
    _flat_fill_report,
    _have_dask,
    _pool_init,
    _PoolRunner,
    _quiet_warp,
    _run_point,
    _worker_name,
    detect_gpus,
    parse_gpus,
    run_point,
    worker_plan,
)
from .studies.sweep_plan import (  # noqa: F401
    _UNKNOWN,
    SweepPoint,
    _canon,
    _did_you_mean,
    _plan,
    _scene_error,
    _scene_path,
    _task,
    _validate_base,
    _validate_plan,
    expand_grid,
)
from .studies.sweep_table import (  # noqa: F401
    _PARTIAL_PLAN,
    _PARTIAL_TABLE,
    _cell,
    _columns,
    _has_complete_table,
    _jsonable,
    _row_path,
    _unlink,
    _write_json,
    _write_row,
    read_rows,
    write_table,
)
