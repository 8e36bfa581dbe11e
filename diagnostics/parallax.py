"""Can one wrist image tell where the target is? The geometry, with perfect detection.

The wrist camera sits 8 cm off the tool axis along the hand's x and looks 30 deg back
toward it (01_collect.CAMERA_IN_HAND). A point below the tool is then seen along the ray
of slope (x - 8 cm) / depth: an offset in x and a change of the hand's height move it in
the image alike, while y has no such term. The paper's pose features are increments, so
no window says how high the hand is (02_preprocess --extra height adds it).

This diagnostic projects the target's centre (the connector's socket, the peg's hole) into
the wrist camera, the same camera model as Env.wrist_view (lib/camera.py, checked against
it first), for every second approach frame (phase 0) of a demonstrations folder. It then
fits least squares of the target's xy offset from the TCP: on the image coordinates
alone, and on the image coordinates plus the TCP's height (both quadratic). Fitted on the first
--train-episodes episodes, scored on the rest. No encoder is involved: this is the
ceiling that any image encoder could reach.

Run:
    .venv/bin/python diagnostics/parallax.py --data data/connector
prints the camera check and one line of R^2 (x, y) per regressor set. About 15 s of CPU for 200
episodes (it rebuilds each scene to read the target's position).
"""
import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from lib import import_stage  # noqa: E402
from lib.camera import camera_pose, target_xyz, to_camera  # noqa: E402

C = import_stage("01_collect")
pre = import_stage("02_preprocess")


def check_camera(task, seed):
    """Disagreement with Env.wrist_view at a start pose: (eye m, |1 - axis cosine|)."""
    env = C.make_env(task, seed, 8)
    try:
        env.reset()
        eye_sim, tgt_sim, _ = env.wrist_view()
        tp, tq = env.robot.tcp_pose()[:2]
        eye, Rc = camera_pose(tp, tq, env.task.tool_tip_in_hand_m)
    finally:
        env.close()
    return float(np.linalg.norm(eye - eye_sim)), abs(float(1 - Rc[:, 2] @ (tgt_sim - eye_sim) / 0.1))


def approach_rows(raw):
    """[(episode, u, v, tcp height m, target dx m, dy m)] over every 2nd approach frame."""
    try:
        files = pre.episode_files(raw)
    except pre.PreprocessError as e:
        raise SystemExit(f"error: {str(e).replace('--raw', '--data', 1)}")
    rows, task = [], None
    for i, path in enumerate(files):
        a, meta = C.load_episode(path)
        task = meta["task"]
        env = C.make_env(task, int(meta["seed"]), 8)
        env.render_enabled = False
        try:
            env.reset()
            tip, s = env.task.tool_tip_in_hand_m, target_xyz(env)
        finally:
            env.close()
        for k in np.flatnonzero(a["phase"] == 0)[::2]:
            eye, Rc = camera_pose(a["tcp_pos"][k], a["tcp_quat"][k], tip)
            d = to_camera(s[None], eye, Rc)[0]            # camera frame: (up, right, depth)
            off = s[:2] - a["tcp_pos"][k][:2]
            rows.append((i, d[1] / d[2], d[0] / d[2], a["tcp_pos"][k][2], off[0], off[1]))
    return np.array(rows), task


def r2_split(X, y, train):
    """R^2 on the held-out rows of a least-squares fit (with intercept) on `train` rows."""
    X = np.c_[X, np.ones(len(X))]
    w = np.linalg.lstsq(X[train], y[train], rcond=None)[0]
    res = y[~train] - X[~train] @ w
    return 1.0 - res.var() / y[~train].var()


def main(argv=None):
    ap = argparse.ArgumentParser(description="Can one wrist image tell where the target is? "
                                 "Least squares of the target's offset on its exact image "
                                 "position, without and with the TCP's height.")
    ap.add_argument("--data", required=True, help="demonstrations folder (01_collect --out)")
    ap.add_argument("--train-episodes", type=int, default=170,
                    help="fit on the first N episodes, score on the rest")
    args = ap.parse_args(argv)
    if not os.path.isdir(args.data):
        raise SystemExit(f"error: --data {args.data}: not a folder")
    r, task = approach_rows(args.data)
    train = r[:, 0] < args.train_episodes
    if train.all() or not train.any():
        raise SystemExit(f"error: --train-episodes {args.train_episodes}: leaves no episode "
                         f"to fit or to score ({int(r[:, 0].max()) + 1} episodes)")
    eye_err, axis_err = check_camera(task, 0)
    print(f"camera model vs Env.wrist_view: eye {eye_err:.1e} m, |1 - axis cosine| {axis_err:.1e}")
    u, v, h = r[:, 1], r[:, 2], r[:, 3]
    image = np.c_[u, v, u * v, u ** 2, v ** 2]
    with_h = np.c_[image, h, u * h, v * h, h ** 2]
    print(f"{task}: {len(r)} approach frames, TCP height {1e3 * h.min():.0f}-{1e3 * h.max():.0f} mm, "
          f"scored on episodes {args.train_episodes} on")
    for name, X in (("image position only", image), ("image position + TCP height", with_h)):
        print(f"  {name:28s} R^2 x {r2_split(X, r[:, 4], train):.3f}  y {r2_split(X, r[:, 5], train):.3f}")


if __name__ == "__main__":
    main()
