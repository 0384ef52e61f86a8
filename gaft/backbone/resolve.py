"""Weights by name: what ``--model.backbone.weights`` names, resolved to a file or directory.

``weights`` is a path, a release name (every DINOv2 preset: ``dinov2_vits14``, ``dinov2_vitb14_reg``, ...)
or a Hugging Face hub id (``facebook/dinov2-small``). A name resolves in this order, the first hit wins:

1. an existing path of that name;
2. the torch hub cache, ``$TORCH_HOME/hub/checkpoints/<release file>`` (where ``torch.hub.load`` puts it),
   checked against its SHA-256 lock (:mod:`gaft.backbone.hub`);
3. the Hugging Face cache of the matching hub id (``facebook/dinov2-small``, ``facebook/dinov2-with-
   registers-small``, ...) when ``huggingface_hub`` is installed;
4. a download of the release URL into the torch hub cache.

Offline (``offline=True``, ``--model.backbone.offline``, ``GAFT_OFFLINE=1`` or ``HF_HUB_OFFLINE=1``)
nothing touches the network and a miss says where to put the file. A hub id is looked up in the
Hugging Face cache, and downloaded by ``huggingface_hub`` when online. Results are remembered per
process, so building and hashing a backbone resolve once. docs/method.md §14 D5.6.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from gaft.backbone import hub
from gaft.backbone.weights import WeightsFormatError
from gaft.errors import UserError

# preset → Hugging Face hub id of the same weights (converted by Hugging Face from the release)
HF_IDS = {
    "dinov2_vits14": "facebook/dinov2-small",
    "dinov2_vitb14": "facebook/dinov2-base",
    "dinov2_vitl14": "facebook/dinov2-large",
    "dinov2_vits14_reg": "facebook/dinov2-with-registers-small",
    "dinov2_vitb14_reg": "facebook/dinov2-with-registers-base",
    "dinov2_vitl14_reg": "facebook/dinov2-with-registers-large",
}
RELEASE_NAMES = tuple(HF_IDS)
OFFLINE_ENVS = ("GAFT_OFFLINE", "HF_HUB_OFFLINE")
_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")
_HF_FILES = ("model.safetensors", "pytorch_model.bin")
_FILE_SUFFIXES = (".pth", ".pt", ".bin", ".ckpt", ".safetensors")  # a missing file, never a hub id


class WeightsNotFoundError(UserError, FileNotFoundError):
    """Weights that are neither a file, nor in a cache, nor to be downloaded (offline, unknown name)."""


@dataclass(frozen=True)
class ResolvedWeights:
    """Where a weights name led: the file or Hugging Face directory, how it was found, the name records show."""

    path: Path
    source: str  # "path", "torch hub cache", "download", "hugging face cache", "hugging face hub"
    label: str  # the file name (release), or the hub id


_RESOLVED: dict[tuple[str, bool, str], ResolvedWeights] = {}  # (weights, offline, torch hub folder)


def is_offline(flag: bool | None = False) -> bool:
    """Offline when asked for, or when ``GAFT_OFFLINE`` / ``HF_HUB_OFFLINE`` is set to a true value."""
    return bool(flag) or any(hub._truthy(os.environ.get(name)) for name in OFFLINE_ENVS)


def weights_label(weights: str | Path) -> str:
    """What a record names the weights by, without any I/O: a file name, a release file name or a hub id."""
    text = str(weights)
    if Path(text).expanduser().exists():
        return Path(text).name
    for (key, _, _), found in _RESOLVED.items():
        if key == text:
            return found.label
    if text in RELEASE_NAMES:
        return hub.release_file_name(text)
    return text if _HUB_ID.match(text) else Path(text).name


def resolve_weights(weights: str | Path, *, offline: bool | None = False, progress: bool = True) -> ResolvedWeights:
    """Resolve a path, release name or hub id (see the module docstring); raises a :class:`UserError` subclass."""
    key = (str(weights), is_offline(offline), str(hub.checkpoints_dir()))
    if key not in _RESOLVED:
        _RESOLVED[key] = _resolve(str(weights), offline=key[1], progress=progress)
    found = _RESOLVED[key]
    if not found.path.exists():  # deleted since: look again
        del _RESOLVED[key]
        return resolve_weights(weights, offline=offline, progress=progress)
    return found


def forget() -> None:
    """Drop what this process resolved (tests; a cache emptied by hand)."""
    _RESOLVED.clear()


def _resolve(text: str, *, offline: bool, progress: bool) -> ResolvedWeights:
    path = Path(text).expanduser()
    if path.exists():
        return ResolvedWeights(path, "path", path.name)
    if text in RELEASE_NAMES:
        return _release(text, offline=offline, progress=progress)
    if _HUB_ID.match(text) and not text.startswith((".", "~")) and path.suffix.lower() not in _FILE_SUFFIXES:
        return _hf_id(text, offline=offline)
    known = ", ".join(RELEASE_NAMES)
    raise WeightsNotFoundError(f"backbone weights not found: {path} is no file, and {text!r} is neither a release "
                               f"name ({known}) nor a Hugging Face id (org/name)")


def _release(name: str, *, offline: bool, progress: bool) -> ResolvedWeights:
    file = hub.checkpoints_dir() / hub.release_file_name(name)
    if file.is_file():
        if not hub.looks_like_torch_file(file):
            raise WeightsFormatError(f"{file} (torch hub cache) is not a torch checkpoint; delete it and run again "
                                     f"to download {hub.release_url(name)} anew")
        hub.check_lock(file, source="torch hub cache")
        return ResolvedWeights(file, "torch hub cache", file.name)
    cached = _hf_cached(HF_IDS[name])
    if cached is not None:
        return ResolvedWeights(cached, "hugging face cache", HF_IDS[name])
    url = hub.release_url(name)
    if offline:
        raise WeightsNotFoundError(
            f"backbone weights {name!r} are not here and gaft is offline (--model.backbone.offline, GAFT_OFFLINE or "
            f"HF_HUB_OFFLINE): download {url} and put it at {file} (or pass its path as the weights)")
    hub.download(url, file, progress=progress)
    return ResolvedWeights(file, "download", file.name)


def _hf_cached(repo_id: str) -> Path | None:
    """The snapshot directory of ``repo_id`` in the Hugging Face cache with a weights file, else None."""
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:
        return None
    for name in _HF_FILES:
        found = try_to_load_from_cache(repo_id, name)
        if isinstance(found, str) and Path(found).is_file():
            return Path(found).parent
    return None


def _hf_id(repo_id: str, *, offline: bool) -> ResolvedWeights:
    cached = _hf_cached(repo_id)
    if cached is not None:
        return ResolvedWeights(cached, "hugging face cache", repo_id)
    try:
        import huggingface_hub
        from huggingface_hub.errors import EntryNotFoundError
    except ImportError:
        raise WeightsNotFoundError(f"backbone weights {repo_id!r} look like a Hugging Face id, and huggingface_hub "
                                   "is not installed: pip install huggingface_hub, or pass a local path") from None
    if offline:
        raise WeightsNotFoundError(f"backbone weights {repo_id!r} are not in the Hugging Face cache and gaft is "
                                   f"offline: run 'hf download {repo_id}' on a connected machine, or pass a path")
    try:
        for name in _HF_FILES:
            try:
                file = huggingface_hub.hf_hub_download(repo_id, name)
                huggingface_hub.hf_hub_download(repo_id, "config.json")
                return ResolvedWeights(Path(file).parent, "hugging face hub", repo_id)
            except EntryNotFoundError:
                continue
    except Exception as exc:  # repository missing, no network, HTTP errors: huggingface_hub's own messages
        raise WeightsNotFoundError(f"backbone weights {repo_id!r}: no such path, and from the Hugging Face hub: "
                                   f"{exc}") from None
    raise WeightsNotFoundError(f"Hugging Face repository {repo_id!r} holds neither {' nor '.join(_HF_FILES)}")
