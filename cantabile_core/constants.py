"""Every constant of the Cantabile method, in one place, each with its reason.

Equation numbers and names follow the method's "Score-to-contact dynamics
interface" section; the values are the defaults the issues specify.
"""

import math

# Control and physics rates (RoboPianist's, unchanged): 20 Hz control, 200 Hz physics.
CONTROL_TIMESTEP = 0.05  # s; score onsets are discretised to this grid.
PHYSICS_TIMESTEP = 0.005  # s; onsets are sensed at this rate (10 substeps per step).
FRAMES_PER_SECOND = 1.0 / CONTROL_TIMESTEP

NUM_KEYS = 88  # A0 (MIDI 21) .. C8 (MIDI 108).
MIN_MIDI_PITCH = 21
MAX_MIDI_PITCH = 108

# Velocity map (Eq. 2, sensing.py) v = clip((|omega| - OMEGA_MIN) / (OMEGA_MAX - OMEGA_MIN) * 126, 0, 126) + 1.
# OMEGA_MIN: below this angular speed a key press is a silent "ghost" press (the
# 5th percentile of crossing speeds under random actions is 0.85 rad/s).
OMEGA_MIN = 0.39  # rad/s
# OMEGA_MAX = 6.0 m/s hammer speed (fff) / (0.15 m key lever x 5 action ratio).
OMEGA_MAX = 6.0 / (0.15 * 5.0)  # = 8.0 rad/s
MIN_VELOCITY = 1
MAX_VELOCITY = 127

# Velocity tolerance rho(e) = exp(ln(RHO_AT_TOLERANCE) * (e / RHO_TOLERANCE)^2):
# rho(0) = 1 and rho(+-20) = 0.05, i.e. 20 MIDI steps (about one dynamic level) is "wrong".
RHO_TOLERANCE = 20.0
RHO_AT_TOLERANCE = 0.05
RHO_LOG = math.log(RHO_AT_TOLERANCE)

# Composite reward r = r_note + LAMBDA_VEL * r_vel + LAMBDA_ONSET * r_onset.
LAMBDA_VEL = 0.2  # velocity fidelity weight (method default).
LAMBDA_ONSET = 0.5  # onset coverage weight: keeps loudness from being bought by skipping notes.

# Observation look-ahead.
N_NOTE_LOOKAHEAD = 10  # RoboPianist's note-goal look-ahead (steps after t).
N_VEL_LOOKAHEAD = 2  # velocity-goal look-ahead: steps t .. t + N_VEL_LOOKAHEAD.

# Intensity command g_cmd = clip(round(c * g), 1, 127); randomised per episode in this range.
INTENSITY_MIN = 0.5
INTENSITY_MAX = 1.5
INTENSITY_DEFAULT = 1.0

# Metrics.
VELOCITY_F1_TOLERANCE = 8  # tau, MIDI velocity steps: the default Velocity F1 tolerance.
TAU_TABLE = (4, 8, 12, 15)  # the tolerance table of the evaluation.
ONSET_FRAME_EPSILON = 1e-6  # frames; guards floor(t * fps) against float round-down.

# Residual policy a = clip(a_base + ALPHA * (m_f * a_res), a_min, a_max).
RESIDUAL_ALPHA = 0.2  # small enough that the residual refines rather than replaces the base.

# Expressive subset of PIG: velocity std >= 10 and no note at or below velocity 4.
EXPRESSIVE_MIN_VELOCITY_STD = 10.0
EXPRESSIVE_MAX_GHOST_VELOCITY = 4
