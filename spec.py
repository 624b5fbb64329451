"""The facts that the planner and the judge share, in one place below both.

``throw_task.py``, ``trajopt.py`` and ``robot.py`` (the planner's side) and ``replay.py``
(the judge) read these numbers from here, so that the judge never has to import the planner
to know what it judges against. This module imports nothing of the project.

- :data:`GRAVITY`: SPEC section 3 ("Gravity 9.81 m/s^2 along -z"); the ballistic flight of
  section 5 uses the same value.
- :data:`SUCCESS_TOLERANCE`: SPEC section 5 ("Success: error < 0.04 m"), also the release
  window's tolerance of section 8.
- :func:`release_bounds`: SPEC section 5 asks for a release time eta in (0, T); this project
  keeps it :data:`RELEASE_FRACTION` (4 %-96 %) of the horizon T inside that interval, for
  every solver and decoder alike.

Units: m, s.
"""

from __future__ import annotations

GRAVITY = 9.81  # [m/s^2] along -z of the world (SPEC section 3)
SUCCESS_TOLERANCE = 0.04  # [m] a throw succeeds when its landing error is below this (SPEC section 5)
# Release time bounds as fractions of the horizon T: eta in [0.04 T, 0.96 T], inside (0, T).
RELEASE_FRACTION = (0.04, 0.96)


def release_bounds(horizon: float) -> tuple[float, float]:
    """Bounds (lo, hi) [s] on the release time eta for a throw of ``horizon`` T [s]:
    :data:`RELEASE_FRACTION` of T, 4 % of T from either end."""
    if not horizon > 0.0:
        raise ValueError(f"release_bounds: the horizon must be a positive time in s, got {horizon}")
    lo, hi = RELEASE_FRACTION
    return lo * horizon, hi * horizon
