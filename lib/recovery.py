"""Recovery demonstrations (DART, Laskey et al. 2017), not in the paper: the kicks that
01_collect's run_episode gives the executed target with --recovery-noise-mm (the
approach) and --search-noise-mm (the touch search). Off by default; 01_collect keeps the
names (`01_collect.recovery_kick`), and 02_preprocess reads the executed targets
(exec_pos) they leave in an episode.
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
# Late kicks (--late-noise-mm): in the approach's last LATE_KICK_HEIGHT_M above the surface
# the tool will touch first (the connector's wall top), where the expert has closed its
# offset long before and a policy that stalls arrives 4-9 mm off.
LATE_KICK_HEIGHT_M = 0.012


def late_kick(rng, sigma_m, height_m):
    """xy kick (m, world) on RECOVERY_KICK_P of the approach steps with the tool less than
    LATE_KICK_HEIGHT_M above the surface, or None. height_m None: not in the approach."""
    if sigma_m <= 0 or height_m is None or height_m >= LATE_KICK_HEIGHT_M:
        return None
    if rng.random() >= RECOVERY_KICK_P:
        return None
    return rng.normal(0.0, sigma_m, 2)


def recovery_kick(rng, sigma_m, step, phase):
    """xy kick (m, world) added to the executed target at control step `step`, or None.
    sigma_m: (approach sd, search sd) in m; phase: 0 approach, 1 search, else none."""
    if phase not in (0, 1) or sigma_m[phase] <= 0 or step < 1:
        return None                     # step 0 is the start hold
    first_move = phase == 0 and step == 1
    if not first_move and rng.random() >= RECOVERY_KICK_P:
        return None
    return rng.normal(0.0, sigma_m[phase], 2)
