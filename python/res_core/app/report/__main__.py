"""``python -m res_core.app.report``: the same as ``res-report``."""
import sys

from res_core.app.report import res_report_main

sys.exit(res_report_main())
