"""The deployment runtime (layer 3): detector bundles, :class:`HazardDetector`, the records' schema.

Nothing here imports Lightning or the training code: a robot needs torch, NumPy, OpenCV and safetensors.
See :mod:`gaft.deploy.bundle` for the bundle format and :mod:`gaft.deploy.detector` for the API. The
deployable probe (fit, record, files) lives in :mod:`gaft.evaluation.deploy_probe`.
"""

from gaft.deploy.bundle import Bundle, BundleError, read_bundle, write_bundle
from gaft.deploy.detector import Detection, DetectorInputError, DeviceError, HazardDetector
from gaft.deploy.network import DetectorModule, DetectorNetwork

__all__ = [
    "Bundle",
    "BundleError",
    "Detection",
    "DetectorInputError",
    "DetectorModule",
    "DetectorNetwork",
    "DeviceError",
    "HazardDetector",
    "read_bundle",
    "write_bundle",
]
