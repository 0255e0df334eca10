"""Test-wide settings: nothing leaves the machine, nothing depends on ../shared/."""

import os

# rerun's viewer and SDK have usage analytics on by default: keep them off in every test.
os.environ.setdefault("RERUN_ANALYTICS", "false")
