import sys

from res_core.app.sweep import res_sweep_main

sys.exit(res_sweep_main())
