import os

# Tests run on the CPU with deterministic, single-threaded-friendly settings.
os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")
