"""Settings shared by the whole suite."""

import os

from hypothesis import HealthCheck, settings

# Property tests draw the same examples on every run and machine: a red CI can be replayed,
# and a green one is not luck.  HYPOTHESIS_PROFILE=explore searches afresh each run.
settings.register_profile("ci", derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("explore", deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
