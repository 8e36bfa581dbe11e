"""The feature layout: the windows' lengths and the names and widths of the force, pose
and action columns (Table I, Sec. IV "Pipeline"). Its one home.

02_preprocess computes the features in this layout (and re-exports every name here),
sota.Config takes its input widths from it, and lib/checkpoint compares a checkpoint's
stored layout with it. Plain Python, no simulator and no torch, so that `import sota`
loads nothing of the world (02_preprocess imports 01_collect, and so PyBullet).

    FEATURE_LAYOUT   the paper's layout (no extra features): T_w 8, T_h 16, d_force 9,
                     d_pose 10, d_action 10
    feature_layout(extra)   the layout of a dataset built with `02_preprocess --extra`
"""

T_W = 8                    # observation window length T_w (Table I)
T_H = 16                   # action chunk length T_h (Table I)

# Direction floors of the F/T split (02_preprocess.force_features, which says how they
# were measured): direction = v / max(|v|, floor).
FORCE_FLOOR_N = 0.05
TORQUE_FLOOR_NM = 0.002
# The centre-of-pressure feature divides by max(f_z, COP_FZ_FLOOR_N) (02_preprocess._cop).
COP_FZ_FLOOR_N = 0.5

FORCE_NAMES = ("f_norm_n", "f_dir_x", "f_dir_y", "f_dir_z",
               "tau_norm_nm", "tau_dir_x", "tau_dir_y", "tau_dir_z", "gripper_force_n")
_ROT6D = ("r00", "r10", "r20", "r01", "r11", "r21")  # first two columns of dR, column-major
POSE_NAMES = ("dpos_x_m", "dpos_y_m", "dpos_z_m") + tuple("drot_" + s for s in _ROT6D) + (
    "gripper_pos",)
ACTION_NAMES = ("dtarget_x_m", "dtarget_y_m", "dtarget_z_m") + tuple(
    "dtarget_rot_" + s for s in _ROT6D) + ("gripper_cmd",)

# Optional features beyond the paper's (`02_preprocess --extra`, default none): name ->
# (the modality it joins, the columns it appends after that modality's own). What each one
# computes, and why, is 02_preprocess's (EXTRAS).
LEAD_Z = "lead_z"         # the action extra that 04_rollout commands against the measured TCP
EXTRA_FEATURES = {"cop": ("force", ("cop_x_m", "cop_y_m")),
                  "height": ("pose", ("tcp_z_m",)),
                  LEAD_Z: ("action", ("lead_z_m",))}
EXTRA_NAMES = {name: cols for name, (_, cols) in EXTRA_FEATURES.items()}


class LayoutError(ValueError):
    """An unknown extra feature, in a flag or in a stored layout."""


def extras_of(extra, modality):
    """The names among `extra` that add columns to `modality` ("force", "pose", "action")."""
    return [e for e in extra if EXTRA_FEATURES[e][0] == modality]


def feature_layout(extra=()):
    """The feature layout of a dataset built with these extra features (default: the
    paper's, FEATURE_LAYOUT). Datasets and checkpoints store it; training and rollout
    compare it field by field (lib.checkpoint.layout_mismatch)."""
    extra = tuple(extra or ())
    unknown = [e for e in extra if e not in EXTRA_NAMES]
    if unknown:
        raise LayoutError(f"--extra {unknown[0]!r}: unknown feature "
                          f"(known: {', '.join(EXTRA_NAMES)})")
    force = list(FORCE_NAMES) + [n for e in extras_of(extra, "force") for n in EXTRA_NAMES[e]]
    pose = list(POSE_NAMES) + [n for e in extras_of(extra, "pose") for n in EXTRA_NAMES[e]]
    action = list(ACTION_NAMES) + [n for e in extras_of(extra, "action") for n in EXTRA_NAMES[e]]
    layout = {
        "schema": "sota-features-v1",
        "names": {"force": force, "pose": pose, "action": action},
        "d_force": len(force),
        "d_pose": len(pose),
        "d_action": len(action),
        "T_w": T_W,
        "T_h": T_H,
        "direction_floor": {"force_n": FORCE_FLOOR_N, "torque_nm": TORQUE_FLOOR_NM},
        "frames": {"wrench": "tcp", "translation_increment": "world",
                   "rotation_increment": "world (left): dR_k = R_k R_{k-1}^T",
                   "rot6d": "first two columns of dR (Zhou et al. 2019), Gram-Schmidt back"},
        "quat_order": "xyzw",
    }
    if extra:            # only when set: layouts written before the option stay equal
        layout["extra"] = list(extra)
        if "cop" in extra:
            layout["cop_fz_floor_n"] = COP_FZ_FLOOR_N
    return layout


def extra_of(layout):
    """The extra features a stored layout (dataset or checkpoint) was built with."""
    return tuple((layout or {}).get("extra", ()))


def layout_for(stored):
    """The layout this code computes for a stored one's extra features: what a dataset or
    checkpoint must equal field by field (LayoutError for an unknown feature)."""
    return feature_layout(extra_of(stored))


FEATURE_LAYOUT = feature_layout()     # the paper's features (no extras)
