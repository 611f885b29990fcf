"""deploy"""

from torchsss.deploy.onnx import *  # noqa: F403
from torchsss.deploy.onnx import __all__  # noqa: F401
