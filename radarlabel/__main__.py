import sys

from radarlabel.cli import main

sys.exit(main())
