import sys

from needle_opt.app.cli import main

sys.exit(main())
