"""Test-wide settings: nothing leaves the machine, nothing depends on ../shared/."""

import os

# rerun's viewer sends usage analytics unless its config disables them or ``CI`` is set
# (rerun 0.41 reads no RERUN_ANALYTICS variable). The tool already starts its viewer with CI=1;
# setting it here covers any rerun process a test might start.
os.environ.setdefault("CI", "1")
