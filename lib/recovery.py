"""Recovery demonstrations (DART, Laskey et al. 2017), not in the paper: the kicks that
01_collect's run_episode gives the executed target with --recovery-noise-mm (the
approach), --search-noise-mm (the touch search) and --lift-noise-mm (a lift off the
surface in contact, for an expert that can resume after one: erase). Off by default;
01_collect keeps the names (`01_collect.recovery_kick`, `01_collect.lift_kick`), and
02_preprocess reads the executed targets (exec_pos) they leave in an episode.
"""

# A scripted expert's approach is a smooth servo, so after its first move the pose
# history alone predicts every later action, and a policy trained on it copies the
# history instead of looking (docs/notebook/connector.md: the first move decides the
# whole approach). With recovery noise the executed xy target is kicked off the expert's
# now and then: in the approach (phase 0) always on the first move and then on
# RECOVERY_KICK_P of the steps, in the touch search (phase 1, optional, smaller kicks)
# on RECOVERY_KICK_P of its steps; each kick is N(0, s^2) per world axis. A step is
# kicked only where the expert's stage and the task's phase agree (an expert still
# approaching while the task already reports contact is left alone). The expert
# continues from where it was kicked (its target, `expert.pos`, takes the kick: every
# expert here keeps its target there), so the steps after a kick record the expert's
# correction from a state its clean self never visits, and only the image (or, in the
# search, the touch) says which way that correction goes. The label stays the expert's
# own action (action_pos); the executed target is saved as exec_pos, and 02_preprocess
# takes each action increment from the executed target before it, the target in force at
# run time.
RECOVERY_KICK_P = 0.1


def recovery_kick(rng, sigma_m, step, phase):
    """xy kick (m, world) added to the executed target at control step `step`, or None.
    sigma_m: (approach sd, search sd) in m; phase: 0 approach, 1 search, else none."""
    if phase not in (0, 1) or sigma_m[phase] <= 0 or step < 1:
        return None                     # step 0 is the start hold
    first_move = phase == 0 and step == 1
    if not first_move and rng.random() >= RECOVERY_KICK_P:
        return None
    return rng.normal(0.0, sigma_m[phase], 2)


# A policy that wipes lifts off now and then with ink still on the surface, and from
# there it is in states no demonstration visits: the expert lifts only once the surface is
# clean (docs/notebook/erase.md). A lift kick raises the executed target in contact by
# U(LIFT_MIN_FRAC, 1) times the given height, on LIFT_KICK_P of the steps where the expert
# and the task agree that the tool is in contact (phase 1). The expert resumes from the
# raised target (`expert.lifted`): it comes back down onto the ink that is left, presses
# and wipes on, and those steps are what the kick adds to the labels. The kick itself is
# never a label (the row of the kicked step is the expert's own target, as for the xy kicks).
LIFT_KICK_P = 0.02
LIFT_MIN_FRAC = 0.25


def lift_kick(rng, lift_m, phase):
    """Upward kick (m, world z) added to the executed target, or None. lift_m: the largest
    lift (m); phase: the agreed phase (lifts only in contact, phase 1)."""
    if lift_m <= 0 or phase != 1 or rng.random() >= LIFT_KICK_P:
        return None
    return float(lift_m * rng.uniform(LIFT_MIN_FRAC, 1.0))
