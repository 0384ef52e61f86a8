import os
import sys
from pathlib import Path

import pytest

# The shared fixture builders (synth_fixtures, rgbd_fixtures, ...) live in tests/; the test files in the
# folders below it mirror the package layout and import them by name.
sys.path.insert(0, str(Path(__file__).resolve().parent))

# Tests run on the CPU.
os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")

# Under pytest-xdist (`make test`: one worker per core, up to four) each worker and the processes it starts take
# their share of the cores, unless OMP_NUM_THREADS is set: more OpenMP threads than cores only wait for each
# other. Set before torch is imported.
if "PYTEST_XDIST_WORKER_COUNT" in os.environ:
    _cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, _cpus // int(os.environ["PYTEST_XDIST_WORKER_COUNT"]))))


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


# End-to-end tests (marker "e2e"): they run whole commands, fits, studies or other interpreters, and take most of
# the suite's time; `make test-fast` leaves them out. Whole modules by path, single tests by node id; a test
# may also carry @pytest.mark.e2e itself.
E2E_MODULES = (
    "test_bench_smoke.py", "test_packaging.py", "test_user_errors.py",
    "modules/test_resume.py", "pipelines/test_stage1_cli.py", "pipelines/test_golden.py",
    "pipelines/test_ablations.py", "pipelines/test_gaft_test.py", "deploy/test_detect_user_errors.py",
    "deploy/test_detect_bag.py", "deploy/test_detect_clips.py", "deploy/test_export_gate.py",
)
E2E_TESTS = (
    "pipelines/test_study.py::test_interrupted_study_resumes_without_redoing_finished_steps",
    "pipelines/test_study_launchers.py::test_parallel_two_gives_the_sequential_files",
    "pipelines/test_study_launchers.py::test_submitit_local_executor",
    "pipelines/test_supervised.py::test_every_baseline_runs_end_to_end",
    "pipelines/test_supervised.py::test_planted_shortcut",
    "pipelines/test_supervised.py::test_single_training_per_direction",
    "deploy/test_deploy.py::test_loading_a_bundle_imports_neither_lightning",
    "deploy/test_detect.py::test_gaft_detect_with_a_real_bundle",
    "deploy/test_detect.py::test_detect_on_the_synthetic_hazard_set",
    "modules/test_stage1.py::test_resume_from_last_ckpt_matches",
    "modules/test_stage1_evidence.py::test_the_callback_writes_the_evidence",
    "evaluation/test_report.py::test_report_is_reproducible",
)


def pytest_collection_modifyitems(config, items):
    tests = Path(__file__).resolve().parent
    modules = {item: Path(str(item.fspath)).resolve().relative_to(tests).as_posix() for item in items}
    for item in items:
        node = item.nodeid.split("tests/", 1)[-1]
        if modules[item] in E2E_MODULES or any(node.startswith(prefix) for prefix in E2E_TESTS):
            item.add_marker(pytest.mark.e2e)
    # Under pytest-xdist (`make test`: --dist loadgroup) a module runs on one worker, so that its module-scoped
    # fixtures are built once; the modules that use the golden study (one session-scoped run) share a worker.
    golden = {modules[item] for item in items if "golden_run" in getattr(item, "fixturenames", ())}
    group = {item: "golden" if modules[item] in golden else modules[item] for item in items}
    for item in items:
        item.add_marker(pytest.mark.xdist_group(group[item]))
    # Longest first, so that no worker is left with a long group at the end: the golden group, then the groups
    # with end-to-end tests, then the rest, each in collection order.
    heavy = {group[item] for item in items if item.get_closest_marker("e2e")}
    rank = {name: 0 if name == "golden" else 1 if name in heavy else 2 for name in group.values()}
    first = {}
    for index, item in enumerate(items):
        first.setdefault(group[item], index)
    items.sort(key=lambda item: (rank[group[item]], first[group[item]]))
