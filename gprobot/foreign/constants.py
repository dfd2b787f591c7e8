"""The B21's physical constants, written down again from the spec, not imported.

Every number here is copied by hand from the project's shared B21 spec (its
sections "Robot", "Sonar ring", "Terminals", "Fitness"; the same facts are in
``docs/conventions.md``) so that this generator shares
no code with :mod:`gprobot.config` or :mod:`gprobot.sim`: if either of them
got a constant wrong, the two generators would disagree and the validation
would show it.  Choices that are this generator's own (the wheel track, the
integration step, the beam's angular resolution) are marked *(foreign)*.
"""
from __future__ import annotations

import math

DEG = math.pi / 180.0

# --- robot (b21.md "Robot") ---------------------------------------------------
RADIUS_M = 0.267                 # body disc radius (paper Fig. 1)
SPEED_MPS = 0.1                  # constant forward speed
TURN_RATE_RPS = 40.0 * DEG       # rotation rate in {+40, 0, -40} deg/s, + = left
CONTROL_PERIOD_S = 0.1           # 10 Hz
TIME_LIMIT_S = 300.0             # T = 5 minutes per fitness case
ABORT_M = 0.40                   # any reading < 0.40 m (from the centre) ends the case

# --- sonar ring (b21.md "Sonar ring") -----------------------------------------
N_SONAR = 24
SONAR_SPACING_DEG = 15.0
FIRST_BEARING_DEG = 172.5        # sonar 1; the following ones go clockwise
SONAR_ORIGIN = "centre"          # readings are distances from the robot's centre
SONAR_MAX_TRANSDUCER_M = 5.0     # 30 ms echo window, from the transducer
SONAR_MAX_M = round(SONAR_MAX_TRANSDUCER_M + RADIUS_M, 3)   # 5.267 m from the centre = no echo
BEAM_HALF_DEG = 15.0             # nominal cone +-15 deg (Polaroid 6500 main lobe)
READING_QUANTUM_M = 0.001        # readings are rounded to 1 mm *(foreign's own choice)*


def sonar_bearing_rad(k: int) -> float:
    """Bearing of sonar ``k`` (1-based, the paper's numbering): 172.5 deg - 15 deg (k - 1)."""
    return (FIRST_BEARING_DEG - SONAR_SPACING_DEG * (k - 1)) * DEG


def sonar_bearings_rad() -> list[float]:
    """The 24 bearings, 0-based index i = k - 1."""
    return [sonar_bearing_rad(k) for k in range(1, N_SONAR + 1)]


# --- this generator's own modelling choices *(foreign)* ------------------------
SUBSTEP_S = 0.001                # motion integrated in 1 ms substeps
SUBSTEPS_PER_PERIOD = 100        # CONTROL_PERIOD_S / SUBSTEP_S
TRACK_M = 0.40                   # wheel track of the equivalent differential drive
BEAM_RESOLUTION_DEG = 2.0        # rays over a cone at most this far apart (17 over +-15 deg)
TRACKER_SIGMA_M = 0.005          # external tracker noise, per axis (docs/foreign.md)
TRACKER_SIGMA_RAD = 0.5 * DEG    # tracker heading noise (docs/foreign.md)
START_CLEARANCE_M = 0.45         # drawn start poses: centre this far from every wall, and
                                 # every nominal reading at least this long (brief of item 6)
START_FRONT_M = 1.0              # ... and the front sonars (FM) this long: room to turn round
