"""gaft: Geo-Anchored Fine-Tuning of DINOv2 for hazard identification from rare failures."""

__version__ = "0.1.0"
