import os

import pytest
import torch

# Two cores, several test processes: keep torch from oversubscribing (OpenMP spin-waits).
torch.set_num_threads(int(os.environ.get("TORCHSSS_TEST_THREADS", "1")))

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)


def pytest_collection_modifyitems(config, items):
    skip_gpu = pytest.mark.skip(reason="needs a CUDA device")
    skip_hw = pytest.mark.skip(reason="needs rig hardware; set TORCHSSS_HARDWARE=1")
    skip_compile = pytest.mark.skip(
        reason="compiles torch.compile kernels into a cold cache (about 7 min on 2 cores); set "
               "TORCHSSS_COMPILE_TESTS=1")
    for item in items:
        if "compile" in item.keywords and os.environ.get("TORCHSSS_COMPILE_TESTS") != "1":
            item.add_marker(skip_compile)
        if "gpu" in item.keywords and not torch.cuda.is_available():
            item.add_marker(skip_gpu)
        if "hardware" in item.keywords and os.environ.get("TORCHSSS_HARDWARE") != "1":
            item.add_marker(skip_hw)
