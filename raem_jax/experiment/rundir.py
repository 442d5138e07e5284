"""The run directory (docs/method.md#outputs): its layout, atomic writes, the config check and the step log.

Layout::

    config.toml        the resolved config (what ran)
    frames/            captured views: rgb/*.png, depth/*.exr (float32 z-depth), frames.json (cameras)
    steps.jsonl        one JSON record per finished step (the initial view, then each selection)
    state/             the mapper after the latest step and after stage 1 (resume, stage-1 reuse)
    maps/              a compact copy of the map after each step, for the viewer (snapshots.py)
    map.ply            the final map (3DGS layout)
    metrics.json       the evaluation of the final map
    plots/             risk along the path, masked environment, uncertainty images

Every file is written to a temporary file beside it and renamed into place, so a run killed at
any moment leaves each file either whole or absent. ``steps.jsonl`` is the commit log: a step
counts as finished once its record is in it, and the mapper state of that step is written before
the record.
"""

from __future__ import annotations

import json
import math
import shutil
import tomllib
from pathlib import Path

from .._checks import atomic_write as _atomic_write
from .records import RunMetrics, StepRecord

__all__ = [
    "FORCE_HINT",
    "STAGE1_STATE",
    "RunDirError",
    "append_step",
    "atomic_write",
    "atomic_write_text",
    "inspect",
    "prepare",
    "finished_steps",
    "stage1_finished",
    "read_metrics",
    "read_steps",
    "start",
    "state_path",
]

CONFIG_FILE = "config.toml"
STEPS_FILE = "steps.jsonl"
METRICS_FILE = "metrics.json"
STATE_DIR = "state"
STAGE1_STATE = "stage1.mapper"
#: What a run writes; ``--force`` removes these and nothing else.
RUN_ENTRIES = (CONFIG_FILE, STEPS_FILE, STATE_DIR, "frames", "map.ply", METRICS_FILE, "plots", "maps")
#: How an error that a fresh start would clear ends (the command line says ``--force`` instead).
FORCE_HINT = "start it afresh with force=True"
OTHER_OUT = "choose another output directory"


class RunDirError(ValueError):
    """An output directory that cannot be used: another config, not a run directory, a corrupt log."""


def atomic_write(path, write) -> None:
    """Call ``write(tmp)`` on a temporary path beside ``path``, then rename it into place.

    **Arguments:**

    - ``path``: the destination file.
    - ``write``: a function writing the file's content to the path it is given.
    """
    _atomic_write(path, write)


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write`)."""
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def _json_safe(x):
    """JSON-ready values: non-finite floats become the strings "inf", "-inf", "nan"."""
    if isinstance(x, float) and not math.isfinite(x):
        return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


def dumps(obj, indent=None) -> str:
    """Strict JSON text of ``obj`` (non-finite floats as strings, so any JSON reader parses it)."""
    return json.dumps(_json_safe(obj), indent=indent, allow_nan=False)


def inspect(out_dir, config_text: str, *, force: bool = False) -> bool:
    """What :func:`prepare` finds in ``out_dir``, without writing anything; True when it resumes an earlier run.

    **Arguments:**

    - ``out_dir``: the run directory (absent, empty, or holding a run).
    - ``config_text``: the resolved config as TOML (``dump_config``).
    - ``force``: a run directory of another config, or one whose ``config.toml`` cannot be read,
      is to be started afresh (False is returned).

    **Returns:** Whether the directory holds an earlier run of the same config (to be resumed). Raises
    :class:`RunDirError` for a non-empty directory that is not a run directory, and without
    ``force`` for a run directory of another config or an unreadable ``config.toml``.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise RunDirError(f"output {out} exists and is not a directory")
    if not (out.is_dir() and any(out.iterdir())):
        return False
    cfg = out / CONFIG_FILE
    if not cfg.is_file():
        raise RunDirError(f"output directory {out} is not empty and holds no run (no {CONFIG_FILE}); {OTHER_OUT}")
    try:
        text = cfg.read_text()
        tomllib.loads(text)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        if force:
            return False
        raise RunDirError(f"{cfg}: the run's config cannot be read ({_reason(e)}); {FORCE_HINT}, or choose another output directory") from None
    if text == config_text:
        return True
    if not force:
        raise RunDirError(f"output directory {out} holds a run of a different config; {FORCE_HINT}, or {OTHER_OUT}")
    return False


def start(out_dir, config_text: str) -> None:
    """Start a fresh run of ``config_text`` in ``out_dir``: remove its run files (:data:`RUN_ENTRIES`, nothing else), write ``config.toml``."""
    out = Path(out_dir)
    for name in RUN_ENTRIES:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / CONFIG_FILE, config_text)


def prepare(out_dir, config_text: str, *, force: bool = False) -> bool:
    """Make ``out_dir`` ready for a run of ``config_text``; True when it resumes an earlier run.

    **Arguments:**

    - ``out_dir``: the run directory (created when absent).
    - ``config_text``: the resolved config as TOML (``dump_config``).
    - ``force``: start afresh on a run directory of another config, or one whose ``config.toml``
      cannot be read (its run files are removed).

    **Returns:** Whether the directory holds an earlier run of the same config (to be resumed).
    Raises :class:`RunDirError` as :func:`inspect` does.
    """
    if inspect(out_dir, config_text, force=force):
        return True
    start(out_dir, config_text)
    return False


def _reason(e: BaseException) -> str:
    """A one-line reason for an unreadable file."""
    text = getattr(e, "strerror", None) or str(e) or type(e).__name__
    return text.splitlines()[0]


def read_steps(out_dir) -> list[StepRecord]:
    """The finished steps' records of a run directory (``steps.jsonl``), in order."""
    p = Path(out_dir) / STEPS_FILE
    try:
        return [StepRecord.from_dict(r) for r in _step_objects(p)]
    except (TypeError, ValueError) as e:
        if isinstance(e, RunDirError):
            raise
        raise RunDirError(f"{p}: {e}; {FORCE_HINT}") from None


def finished_steps(out_dir) -> int:
    """How many steps of a run directory are finished (records in ``steps.jsonl``, read as JSON, in order)."""
    return len(_step_objects(Path(out_dir) / STEPS_FILE))


def stage1_finished(out_dir, stage1_views: int) -> bool:
    """Whether a run directory has saved its stage-1 state and recorded its ``stage1_views + 1`` stage-1 steps."""
    return state_path(out_dir, None).is_file() and finished_steps(out_dir) >= stage1_views + 1


def _step_objects(p: Path) -> list[dict]:
    if not p.is_file():
        return []
    records = []
    for n, line in enumerate(p.read_text().splitlines(), 1):
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise RunDirError(f"{p}: line {n} is not valid JSON ({e}); {FORCE_HINT}") from None
    for k, r in enumerate(records):
        if not isinstance(r, dict) or r.get("step") != k:
            raise RunDirError(f"{p}: record {k} has step {r.get('step') if isinstance(r, dict) else r!r}; the log is out of order")
    return records


def append_step(out_dir, record: StepRecord) -> None:
    """Add one step's record to ``steps.jsonl`` (the whole file rewritten atomically)."""
    p = Path(out_dir) / STEPS_FILE
    old = p.read_text() if p.is_file() else ""
    atomic_write_text(p, old + dumps(record.to_dict()) + "\n")


def read_metrics(out_dir) -> RunMetrics:
    """The metrics of a finished run (``metrics.json``); a RunDirError when it is missing or unreadable."""
    p = Path(out_dir) / METRICS_FILE
    try:
        return RunMetrics.from_dict(json.loads(p.read_text()))
    except (OSError, json.JSONDecodeError, TypeError, ValueError) as e:
        raise RunDirError(f"{p}: cannot be read ({_reason(e)})") from None


def state_path(out_dir, step: int | None = None) -> Path:
    """The mapper state after ``step`` (None: the stage-1 state) in a run directory."""
    name = STAGE1_STATE if step is None else f"step_{step:03d}.mapper"
    return Path(out_dir) / STATE_DIR / name
