"""The feature file: Stage-2 features of one backbone, the input of the LOSO protocol.

A ``.npz`` file (read without pickle) with one row per frame, originals and augmented variants:

========================  ==========  ======================================================
key                       dtype/shape meaning
========================  ==========  ======================================================
``features``              float [N,D] pooled feature h(x) of the row
``label``                 int [N]     1 hazard, 0 normal
``scenario``              str [N]     hazard scenario of positives; empty for normals
``source``                str [N]     original frame the row comes from (= ``frame_id`` for originals)
``is_augmented``          bool [N]    the row is an augmented variant of ``source``
``frame_id``              str [N]     unique id of the row
``sequence`` (optional)   str [N]     approach run / traversal; needed for ``normal_split_by: sequence``
``meta_json`` (optional)  str []      JSON object: e.g. ``method``, ``run``, ``pooling``, ``adapter_params``, ``notes``
========================  ==========  ======================================================

Variants exist only for positives (docs/method.md §9) and carry their source's label and scenario.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gaft.errors import UserError
from gaft.io import atomic_open, numpy_file_problem

REQUIRED_KEYS = ("features", "label", "scenario", "source", "is_augmented", "frame_id")
OPTIONAL_KEYS = ("sequence", "meta_json")
STRING_KEYS = ("scenario", "source", "frame_id", "sequence")


class FeatureFileError(UserError, ValueError):
    """A feature file or table breaks the schema; the message names the key and what was expected."""


def _rows(mask: np.ndarray, frame_id: np.ndarray | None = None, limit: int = 5) -> str:
    idx = np.flatnonzero(mask)
    shown = ", ".join(f"{i}" + (f" ({frame_id[i]!r})" if frame_id is not None else "") for i in idx[:limit])
    more = f" and {len(idx) - limit} more" if len(idx) > limit else ""
    return f"row(s) {shown}{more}"


@dataclass
class FeatureTable:
    """Features of originals and variants with the columns of the feature file (validated on creation)."""

    features: np.ndarray  # [N, D] float32
    label: np.ndarray  # [N] int8, 0/1
    scenario: np.ndarray  # [N] str, "" for normals
    source: np.ndarray  # [N] str
    is_augmented: np.ndarray  # [N] bool
    frame_id: np.ndarray  # [N] str
    sequence: np.ndarray | None = None  # [N] str
    meta: dict[str, Any] = field(default_factory=dict)
    origin: str = "feature table"  # file name used in messages

    def __post_init__(self) -> None:
        problems = self._coerce_and_check()
        if problems:
            raise FeatureFileError(f"{self.origin}: " + "; ".join(problems))

    def _coerce_and_check(self) -> list[str]:
        """Every schema problem of the table, in the order a reader fixes them; the columns are coerced to
        their dtypes on the way. A problem that makes the later checks meaningless (a non-float feature
        array, a column of another length, labels that are not 0/1) ends the list there."""
        problem = self._coerce_features()
        if problem:
            return [problem]
        problems = self._coerce_columns()
        if problems:
            return problems
        if not np.isfinite(self.features).all():
            problems.append(f"key 'features' holds NaN or inf in {_rows(~np.isfinite(self.features).all(1))}")
        problem = self._coerce_flags()
        if problem:
            return [*problems, problem]
        problems += self._row_problems()
        problems += self._variant_problems()
        problems += self._scenario_problems(earlier=bool(problems))
        if not isinstance(self.meta, dict):
            problems.append(f"key 'meta_json' must hold a JSON object, got {type(self.meta).__name__}")
        return problems

    def _coerce_features(self) -> str | None:
        """``features`` as float32 [N, D], or why it is not a real float matrix."""
        features = np.asarray(self.features)
        if features.ndim != 2 or features.dtype.kind != "f":
            # integers are no pooled embedding (a label or index array saved under the wrong key), and a cast
            # would hide it; complex values would lose their imaginary part
            numbers = " (features are the pooled float embeddings gaft writes, not integers or booleans)"
            kind = {"c": " (complex: the imaginary part would be dropped)", "i": numbers, "u": numbers,
                    "b": numbers}.get(features.dtype.kind, "")
            return (f"key 'features' must be a real float array [N, D], got dtype {features.dtype}{kind} shape "
                    f"{features.shape}")
        self.features = features.astype(np.float32, copy=False)
        return None

    def _coerce_columns(self) -> list[str]:
        """The per-row columns as arrays of shape [N] (string columns as unicode), or what is wrong with them."""
        problems: list[str] = []
        n = self.features.shape[0]
        for key in ("label", "scenario", "source", "is_augmented", "frame_id", "sequence"):
            value = getattr(self, key)
            if value is None:
                continue
            value = np.asarray(value)
            if value.shape != (n,):
                problems.append(f"key {key!r} must have shape [N] = [{n}] like 'features', got {value.shape}")
                continue
            if key in STRING_KEYS:
                if value.dtype.kind == "S":
                    value = np.char.decode(value, "utf-8")
                if value.dtype.kind != "U":
                    problems.append(f"key {key!r} must hold strings, got dtype {value.dtype}")
                    continue
            setattr(self, key, value)
        return problems

    def _coerce_flags(self) -> str | None:
        """``label`` as int8 0/1 and ``is_augmented`` as bool, or why the first of them cannot be."""
        n = self.features.shape[0]
        label = np.asarray(self.label)
        if label.dtype.kind not in "biu" or not np.isin(label, (0, 1)).all():
            bad = ~np.isin(label, (0, 1)) if label.dtype.kind in "biuf" else np.ones(n, bool)
            where = f" in {_rows(bad)}" if bad.any() else " (values 0 and 1, but not stored as integers)"
            return f"key 'label' must be 0 or 1 (integers), got dtype {label.dtype}{where}"
        self.label = label.astype(np.int8)
        aug = np.asarray(self.is_augmented)
        if aug.dtype.kind not in "bi" or not np.isin(aug, (0, 1)).all():
            return f"key 'is_augmented' must be bool, got dtype {aug.dtype}"
        self.is_augmented = aug.astype(bool)
        return None

    def _row_problems(self) -> list[str]:
        """Row by row: unique non-empty frame ids, a scenario exactly on positives, originals their own source,
        variants only of positives."""
        problems: list[str] = []
        fid, src, scen = self.frame_id, self.source, self.scenario
        pos, orig = self.label == 1, ~self.is_augmented
        if (fid == "").any():
            problems.append(f"key 'frame_id' is empty in {_rows(fid == '')}")
        _, first, counts = np.unique(fid, return_index=True, return_counts=True)
        if (counts > 1).any():
            dup = np.zeros(self.features.shape[0], bool)
            dup[first[counts > 1]] = True
            problems.append(f"key 'frame_id' must be unique; repeated in {_rows(dup, fid)}")
        if (pos & (scen == "")).any():
            problems.append(f"key 'scenario': positives need a scenario, empty in {_rows(pos & (scen == ''), fid)}")
        if (~pos & (scen != "")).any():
            problems.append(f"key 'scenario': normals must leave it empty, set in {_rows(~pos & (scen != ''), fid)}")
        if (orig & (src != fid)).any():
            differs = _rows(orig & (src != fid), fid)
            problems.append(f"key 'source' must equal 'frame_id' for originals; differs in {differs}")
        if (self.is_augmented & ~pos).any():
            problems.append(
                f"key 'is_augmented': variants exist only for positives (docs/method.md §9); normals in "
                f"{_rows(self.is_augmented & ~pos, fid)}"
            )
        return problems

    def _variant_problems(self) -> list[str]:
        """Each variant's source is an original of the file with the variant's label and scenario."""
        fid, src, scen = self.frame_id, self.source, self.scenario
        orig = ~self.is_augmented
        aug_rows = np.flatnonzero(self.is_augmented)
        if not len(aug_rows):
            return []
        by_id = np.flatnonzero(orig)[np.argsort(fid[orig])]  # original rows sorted by frame id
        at = np.clip(np.searchsorted(fid[by_id], src[aug_rows]), 0, max(len(by_id) - 1, 0))
        missing = np.ones(len(aug_rows), bool) if not len(by_id) else fid[by_id][at] != src[aug_rows]
        bad = np.zeros(self.features.shape[0], bool)
        if missing.any():
            bad[aug_rows[missing]] = True
            return [f"key 'source' of variants must name an original frame in the file; unknown in {_rows(bad, fid)}"]
        src_row = by_id[at]
        bad[aug_rows] = (self.label[src_row] != self.label[aug_rows]) | (scen[src_row] != scen[aug_rows])
        if bad.any():
            return [f"variants must carry their source's label and scenario; differ in {_rows(bad, fid)}"]
        return []

    def _scenario_problems(self, earlier: bool) -> list[str]:
        """What LOSO needs of the set: scenarios spelt one way, at least two of them (checked only when
        ``earlier`` found nothing and no spelling clashes), and original normals."""
        problems: list[str] = []
        pos, orig = self.label == 1, ~self.is_augmented
        scenarios = np.unique(self.scenario[pos & orig])
        by_folded: dict[str, list[str]] = {}  # a handful of scenario names
        for name in scenarios.tolist():
            by_folded.setdefault(name.casefold(), []).append(name)
        for spellings in (v for v in by_folded.values() if len(v) > 1):
            problems.append(f"key 'scenario': {', '.join(map(repr, spellings))} differ only in case; spell each "
                            "scenario one way (LOSO would hold them out as separate scenarios)")
        if not earlier and not problems and len(scenarios) < 2:
            problems.append(
                f"key 'scenario': LOSO needs at least two scenarios among original positives, found "
                f"{scenarios.tolist()}"
            )
        if not (~pos & orig).any():
            problems.append("key 'label': no original normal frames")
        return problems

    # views --------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.features.shape[0])

    @property
    def dim(self) -> int:
        return int(self.features.shape[1])

    @property
    def scenarios(self) -> list[str]:
        """Sorted scenario names of the original positives; direction k holds out ``scenarios[k]``."""
        return sorted(np.unique(self.scenario[(self.label == 1) & ~self.is_augmented]).tolist())

    def counts(self) -> dict[str, Any]:
        orig = ~self.is_augmented
        pos = (self.label == 1) & orig
        return {
            "positives": {s: int((pos & (self.scenario == s)).sum()) for s in self.scenarios},
            "normals": int(((self.label == 0) & orig).sum()),
            "variants": int(self.is_augmented.sum()),
        }

    def fingerprint(self) -> str:
        """Short content hash of the rows (order-sensitive), recorded so a resumed run uses the same file."""
        h = hashlib.sha1()
        h.update(np.ascontiguousarray(self.features).tobytes())
        for key in ("label", "is_augmented"):
            h.update(np.ascontiguousarray(getattr(self, key)).tobytes())
        for key in ("scenario", "source", "frame_id"):
            h.update("\x00".join(getattr(self, key).tolist()).encode())
        return h.hexdigest()[:16]


def load_features(path: str | Path) -> FeatureTable:
    """Read and validate a feature file; errors name the file, the key and what was expected."""
    path = Path(path)
    if not path.is_file():
        raise FeatureFileError(f"{path}: feature file not found")
    try:
        problem = numpy_file_problem(path, "npz")
        if problem:
            raise FeatureFileError(f"{path}: not a readable .npz feature file: {problem}")
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as err:
        raise FeatureFileError(f"{path}: not a readable .npz feature file ({err})") from err
    with archive:
        missing = [k for k in REQUIRED_KEYS if k not in archive.files]
        if missing:
            raise FeatureFileError(
                f"{path}: missing key(s) {', '.join(missing)}; a feature file holds {', '.join(REQUIRED_KEYS)} "
                f"and optionally {', '.join(OPTIONAL_KEYS)}"
            )
        arrays: dict[str, Any] = {}
        for key in (*REQUIRED_KEYS, *OPTIONAL_KEYS):
            if key not in archive.files:
                continue
            try:
                arrays[key] = archive[key]
            except ValueError as err:  # object arrays need pickle, which is never enabled
                raise FeatureFileError(
                    f"{path}: key {key!r} cannot be read without pickle ({err}); store strings as a unicode array"
                ) from err
    meta: dict[str, Any] = {}
    if "meta_json" in arrays:
        try:
            meta = json.loads(str(arrays.pop("meta_json")))
        except json.JSONDecodeError as err:
            raise FeatureFileError(f"{path}: key 'meta_json' is not valid JSON ({err.msg})") from err
        if not isinstance(meta, dict):
            raise FeatureFileError(f"{path}: key 'meta_json' must hold a JSON object, got {type(meta).__name__}")
    if arrays["features"].ndim == 2 and arrays["features"].shape[1] == 0:  # a table of rows alone is no feature file
        raise FeatureFileError(f"{path}: key 'features' must have at least one column (D >= 1), got shape "
                               f"{arrays['features'].shape}")
    return FeatureTable(**arrays, meta=meta, origin=str(path))


def save_features(path: str | Path, table: FeatureTable) -> Path:
    """Write ``table`` to ``path`` (.npz) atomically: a temporary file in the same folder, then ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {
        "features": table.features.astype(np.float32, copy=False),
        "label": table.label.astype(np.int8),
        "scenario": table.scenario.astype(str),
        "source": table.source.astype(str),
        "is_augmented": table.is_augmented.astype(bool),
        "frame_id": table.frame_id.astype(str),
        "meta_json": np.array(json.dumps(table.meta, sort_keys=True)),
    }
    if table.sequence is not None:
        arrays["sequence"] = table.sequence.astype(str)
    with atomic_open(path) as handle:  # a file object: np.savez would append ".npz" to a name
        np.savez(handle, **arrays)
    return path


def synthetic_feature_table(
    positives: dict[str, int] | None = None,
    normals: int = 2817,
    variants: int = 20,
    dim: int = 384,
    signal: str = "none",
    strength: float = 3.0,
    variant_noise: float = 0.3,
    normal_sequences: int = 0,
    seed: int = 0,
) -> FeatureTable:
    """Random features with the layout of the paper's hazard set (for tests and benchmarks).

    Args:
        positives: original positives per scenario (default: the paper's 67 log, 57 protrusion).
        normals: original normal frames.
        variants: augmented variants per positive (source feature + Gaussian noise).
        dim: feature width.
        signal: ``none`` (pure noise), ``shared`` (every scenario's positives shifted along one common
            direction) or ``scenario`` (each scenario shifted along its own orthogonal direction).
        strength: length of the shift, in units of the per-feature noise SD.
        variant_noise: SD of the noise that separates a variant from its source.
        normal_sequences: if > 0, normals are grouped into this many sequences (column ``sequence``).
        seed: random seed.
    """
    if signal not in ("none", "shared", "scenario"):
        raise ValueError(f"signal must be 'none', 'shared' or 'scenario', got {signal!r}")
    positives = positives or {"log": 67, "protrusion": 57}
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(rng.normal(size=(dim, len(positives) + 1)))[0].T  # orthonormal directions
    feats, label, scen, src, aug, fid, seq = [], [], [], [], [], [], []
    for k, (name, count) in enumerate(positives.items()):
        base = rng.normal(size=(count, dim))
        if signal == "shared":
            base += strength * basis[0]
        elif signal == "scenario":
            base += strength * basis[k + 1]
        ids = [f"{name}/{i:04d}" for i in range(count)]
        feats.append(base)
        fid += ids
        src += ids
        aug += [False] * count
        if variants:
            var = np.repeat(base, variants, axis=0) + variant_noise * rng.normal(size=(count * variants, dim))
            feats.append(var)
            vids = [f"{i}#aug{v:02d}" for i in ids for v in range(variants)]
            fid += vids
            src += [i for i in ids for _ in range(variants)]
            aug += [True] * (count * variants)
        label += [1] * count * (1 + variants)
        scen += [name] * count * (1 + variants)
        # rows are the originals, then each original's variants: a variant is in its source's approach run
        seq += [f"{name}-run{i // 3:03d}" for i in range(count)]
        seq += [f"{name}-run{i // 3:03d}" for i in range(count) for _ in range(variants)]
    feats.append(rng.normal(size=(normals, dim)))
    fid += [f"normal/{i:05d}" for i in range(normals)]
    src += [f"normal/{i:05d}" for i in range(normals)]
    aug += [False] * normals
    label += [0] * normals
    scen += [""] * normals
    n_seq = max(normal_sequences, 1)
    seq += [f"traverse{(i * n_seq) // normals:03d}" for i in range(normals)]
    return FeatureTable(
        features=np.concatenate(feats).astype(np.float32),
        label=np.array(label, dtype=np.int8),
        scenario=np.array(scen, dtype=str),
        source=np.array(src, dtype=str),
        is_augmented=np.array(aug, dtype=bool),
        frame_id=np.array(fid, dtype=str),
        sequence=np.array(seq, dtype=str) if normal_sequences > 0 else None,
        meta={"method": f"synthetic_{signal}", "pooling": None},
        origin="synthetic feature table",
    )
