import sys

from torchsss.cli import main

sys.exit(main())
