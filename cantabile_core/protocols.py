"""The methods a policy is trained with and the step budgets that make them compute-matched.

  robopianist  lambda_vel = lambda_onset = 0 (RoboPianist's reward), same observation
  e2e          the composite reward (lambda_vel = 0.2, lambda_onset = 0.5)
  residual     a finger-only residual on a frozen base (a checkpoint, or the kinematic
               pianist), composite reward

A baseline run (robopianist or e2e) saves a base checkpoint at BASE_FRACTION (8/11) of its
steps, so a residual on it gets the remaining 3/11 and the two together cost what one
baseline does. A sweep names a residual by its base (`residual_rp`, `residual_e2e`),
trained in the same sweep.

Light on purpose (no torch, no simulator): the command line, the sweep, the studio's job
form and the scripts read the method list and the budgets from here.
"""

METHODS = ("robopianist", "e2e", "residual")
PROTOCOLS = {
    # steps per method: baselines run `baseline`, a residual runs `residual` on the base
    # saved at `base` (= 8/11 of the baseline run).
    "paper": {"baseline": 11_000_000, "base": 8_000_000, "residual": 3_000_000},
    "cpu": {"baseline": 275_000, "base": 200_000, "residual": 75_000},
}
BASE_FRACTION = 8 / 11
MAX_STEPS = max(max(budget.values()) for budget in PROTOCOLS.values())  # the paper protocol's budget

SWEEP_BASE_OF = {"residual_rp": "robopianist", "residual_e2e": "e2e"}
SWEEP_METHODS = tuple(m for m in METHODS if m != "residual") + tuple(SWEEP_BASE_OF)
