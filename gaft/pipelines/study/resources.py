"""The study file's ``slurm`` section: what each job of a step kind asks the scheduler for.

Its keys are :data:`SLURM_KEYS` (the first six are submitit's own names), given for every job and again under
``stage1``, ``probe`` or ``supervised`` for the jobs of one step kind; :data:`SLURM_DEFAULTS` fill what
neither gives. ``cluster`` picks submitit's executor (``slurm``, or ``local``: jobs as local processes).
Each key is checked against its type here, so a refusal names what the key means.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from gaft.pipelines.study.spec import STEP_KINDS, StudyError
from gaft.pipelines.study.values import merge, nest

# what a job asks the scheduler for: key → (expected type, meaning); the first six are submitit's own names
SLURM_KEYS: dict[str, tuple[type | tuple[type, ...], str]] = {
    "timeout_min": (int, "time limit of a job, minutes"),
    "gpus_per_node": (int, "GPUs of a job on each node"),
    "cpus_per_task": (int, "CPU cores of each task (torch threads of the step)"),
    "mem_gb": ((int, float), "memory of a job on each node, GB"),
    "nodes": (int, "nodes of a job (multi-node Stage 1: with trainer.num_nodes)"),
    "tasks_per_node": (int, "tasks (processes) of a job on each node: one per GPU for DDP"),
    "partition": (str, "SLURM partition"),
    "account": (str, "SLURM account"),
    "qos": (str, "SLURM quality of service"),
    "constraint": (str, "SLURM node features (--constraint)"),
    "exclude": (str, "SLURM nodes to leave out"),
    "array_parallelism": (int, "jobs of one array that run at once"),
    "setup": (list, "shell lines run before the step (module load ..., source venv)"),
    "additional_parameters": (dict, "more sbatch options, by name ({mail-type: END})"),
}
SLURM_DEFAULTS = {"timeout_min": 240, "gpus_per_node": 1}
SLURM_CLUSTERS = ("slurm", "local")


def _resources(given: Any, where: str) -> dict[str, Any]:
    """One kind's job resources, each key checked against :data:`SLURM_KEYS` (its type and meaning)."""
    if not isinstance(given, Mapping):
        raise StudyError(f"{where}: expected a mapping, got {type(given).__name__}")
    unknown = sorted(set(given) - set(SLURM_KEYS))
    if unknown:
        raise StudyError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(SLURM_KEYS))}")
    for key, item in given.items():
        kind, meaning = SLURM_KEYS[key]
        if kind is int or kind == (int, float):
            low = 0 if key == "gpus_per_node" else 1
            ok = not isinstance(item, bool) and isinstance(item, kind) and item >= low
            what = f"{'an integer' if kind is int else 'a number'} >= {low}"
        elif kind is list:
            ok, what = isinstance(item, list) and all(isinstance(line, str) for line in item), "a list of shell lines"
        else:
            ok, what = isinstance(item, kind), "text" if kind is str else "a mapping of sbatch options"
        if not ok:
            raise StudyError(f"{where}.{key}: expected {what} ({meaning}), got {item!r}")
    return dict(given)


def slurm_section(value: Mapping[str, Any] | None, source: str) -> tuple[dict[str, dict[str, Any]], str | None]:
    """The ``slurm`` section: per step kind, the common values with the kind's own over them; the cluster."""
    where = f"{source}: slurm"
    raw = nest(value or {})
    cluster = raw.pop("cluster", None)
    if cluster is not None and cluster not in SLURM_CLUSTERS:
        raise StudyError(f"{where}.cluster: expected one of {', '.join(SLURM_CLUSTERS)}, got {cluster!r}")
    common = _resources({k: v for k, v in raw.items() if k not in STEP_KINDS}, where)
    per_kind = {kind: merge(common, _resources(raw.get(kind) or {}, f"{where}.{kind}")) for kind in STEP_KINDS}
    return per_kind, cluster
