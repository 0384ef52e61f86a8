"""The deployment runtime (layer 3): detector bundles, :class:`HazardDetector`, the deployable probe's files.

Nothing here imports Lightning or the training code: a robot needs torch, NumPy, OpenCV and safetensors.
See :mod:`gaft.deploy.bundle` for the bundle format and :mod:`gaft.deploy.detector` for the API.
"""

from gaft.deploy.bundle import Bundle, BundleError, read_bundle, write_bundle
from gaft.deploy.detector import Detection, HazardDetector
from gaft.deploy.network import DetectorModule, DetectorNetwork
from gaft.deploy.probe_file import ProbeFile, ProbeFileError, load_probe, save_probe

__all__ = [
    "Bundle",
    "BundleError",
    "Detection",
    "DetectorModule",
    "DetectorNetwork",
    "HazardDetector",
    "ProbeFile",
    "ProbeFileError",
    "load_probe",
    "read_bundle",
    "save_probe",
    "write_bundle",
]
