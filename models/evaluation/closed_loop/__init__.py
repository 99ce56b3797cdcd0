"""`vadv2-eval closed-loop`: drive highway-env with the planner in the loop.

Every 0.5 s (the rate the model was trained at) the sensor stack, ego state and navigation go to
the planner, through the real service (`--url`, via the SDK) or in-process through the service's
own pipeline (`--model-dir`); the ego follows the chosen trajectory with pure pursuit on steering
and a proportional speed loop at the 10 Hz simulation rate. The rule-based planner is highway-env's
IDM + MOBIL, the same driver that produced the demonstrations.

Policies, all on the same seeds:
    expert          IDM + MOBIL drives throughout (the reference; also the route each seed measures)
    oracle          at every planning step, the expert's trajectory from the *current* state (a copy
                    of the road stepped 3 s), followed like any learned plan: proof that the loop
                    scores a perfect planner, and the DAgger labeller
    deterministic   the regression baseline's single trajectory (PyTorch checkpoint, --baseline)
    vadv2           the top-1 of the distribution
    vadv2-switch    below the confidence threshold the rule-based planner drives that step
    vadv2-filter    the service's rule filter drops proposals hitting predicted agents or leaving
                    predicted lanes; the rule-based planner drives if every proposal conflicts

The first image_history - 1 steps are driven by the expert in every policy: the sensor needs a
full frame history, as in training. Metrics follow CARLA's leaderboard in spirit: route completion
RC = (progress made on the road) / (the expert's progress on the same seed), capped at 1; the
infraction score multiplies 0.60 per collision (CARLA's vehicle-collision penalty; highway-env ends
the episode at a crash) and 0.65 per excursion off the road (CARLA's penalty for hitting the
static layout, which is what leaving a real road means; NAVSIM's drivable-area compliance zeroes
the score instead); driving score DS = RC x IS. Rates carry 95 % Wilson intervals.
"""
