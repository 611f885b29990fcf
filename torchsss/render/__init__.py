"""render"""

from torchsss.render.relight import *  # noqa: F403
from torchsss.render.relight import __all__  # noqa: F401
