import pytest
import torch
from _common import DEVICES


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)
