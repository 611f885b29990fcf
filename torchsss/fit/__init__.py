"""fit"""

from torchsss.fit.loop import *  # noqa: F403
from torchsss.fit.loop import __all__  # noqa: F401
