"""model"""

from torchsss.model.hierarchical import *  # noqa: F403
from torchsss.model.hierarchical import __all__  # noqa: F401
