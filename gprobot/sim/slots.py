"""The layout of the effects' parameter vector: one slot per effect parameter.

Each effect class (``effects.py``) declares which of these slots its parameters
write; the compiled pieces (``pieces.py``) read them by these names.  A vector
may be longer than ``effects.N_PARAMS``: extensions ride at its end.
"""
SPECULAR_ANGLE = 0    # critical incidence angle (rad); >= pi/2 = off
SPECULAR_MODE = 1     # 0: no echo beyond it, 1: one mirror bounce (multipath)
NOISE_ABS = 2         # range noise sigma (m)
NOISE_REL = 3         # range noise sigma as a fraction of the range
RING_PERIOD = 4       # time to fire the whole ring once (s); 0 = all at once
BLIND_MIN = 5         # no echo closer than this to the transducer (m)
CROSSTALK_P = 6       # probability a reading is a neighbour's echo
LATENCY = 7           # command latency (s)
TURN_GAIN = 8         # actual / commanded turn rate
SPEED_SCALE = 9       # actual / commanded forward speed at t = 0
SPEED_DECAY = 10      # fractional speed lost per minute (battery running down)
ROT_ACCEL = 11        # rotational acceleration limit (rad/s^2); 0 = unlimited
TRANS_ACCEL = 12      # translational acceleration limit (m/s^2); 0 = unlimited
ODO_DIST = 13         # odometry distance scale error (fraction)
ODO_HEAD = 14         # odometry heading scale error (fraction)
BEAM_HALF = 15        # beam half-angle (rad); 0 = the nominal SonarConfig
SONAR_LAG = 16        # sonars that report the previous period's reading (bit i: sonar i + 1)
DEAD_SONAR = 17       # a sonar (1-24) that always reads the maximum (no echo); 0 = none
SIDE_LOBE_DEG = 18    # angle of the secondary lobes off the sonar's axis (deg)
SIDE_LOBE_P = 19      # probability per ping that a wall in a side lobe shortens the reading
ABSORB_P = 20         # echo loss probability at grazing incidence on absorbing walls
ABSORB_PARITY = 21    # absorbing walls: the segments whose index has this parity
RING_GROUPS = 22      # ring timing: groups of sonars fired in turn (a divisor of 24; 24 = one by one)
RING_INTERLEAVE = 23  # 1: sonar i in group i mod groups; 0: contiguous blocks of 24 / groups
RING_ORDER = 24       # the n-th group firing of a ring is group n * order_step mod groups
SPECULAR_SOFT = 25    # width (rad) of the logistic ramp of the specular loss around the critical angle; 0 = a hard cut
SPECULAR_TRIALS = 26  # soft specular loss: independent echo trials one ray of the fan stands for (1 = itself)
