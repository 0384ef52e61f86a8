import os
import sys
from pathlib import Path

import pytest

# The shared fixture builders (synth_fixtures, rgbd_fixtures, ...) live in tests/; the test files in the
# folders below it mirror the package layout and import them by name.
sys.path.insert(0, str(Path(__file__).resolve().parent))

# Tests run on the CPU.
os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")


@pytest.fixture(scope="module")
def one_thread():
    """One intra-op thread for a module of tiny-tensor tests: extra threads only spin against each other."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def plain_argv():
    """``sys.argv`` without pytest's arguments, which LightningCLI would warn about beside ``args=``."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "argv", ["gaft"])
        yield
