"""Can the wrist camera see the moment to lift? The erase expert, replayed with its image.

The erase expert knows which marks are still ink (privileged state, occluded ones
included). A policy knows only its 8-frame window. If the last ink is hidden (under the
pad and the hand, or outside the view) for longer than the window before the expert
lifts, identical windows are followed by wiping in one demonstration and by the lift in
another, and the switch cannot be learned. This tool replays the expert of a task
(`erase`: it lifts the step the last mark is erased) on the given seeds and, at every
control step, renders the wrist camera at the policy's size with its segmentation and
depth buffers:

  ink px        pixels of the ink bodies (the marks still inked) in the frame;
  marks seen    marks whose centre is in the frame and not occluded (a depth test at
                the projected pixel: the depth buffer is within 2 mm of the mark's own
                depth), ink or erased: how much of the blob the frame shows. A disc
                at the mark's own height does not count as in front of it, so this
                cannot see a smudge drawn over the ink: ink px can (the ink is drawn
                above the smudges for that reason, tasks/erase.py INK_PROUD_M).

Per seed it prints: the steps from the last frame with ink in view to the lift (the
expert's first step of the retreat), and the share of the marks seen in the frame at
the lift. A lift that follows several ink-free frames with most marks seen is decided
by what the image shows; a lift with the blob half hidden is not.

Run:
    .venv/bin/python diagnostics/erase_visibility.py --task erase --seeds 5000-5019
About 8 s per seed on one core.
"""
import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from lib import import_stage                           # noqa: E402

DEPTH_TOL_M = 0.002     # a mark is seen if nothing lies more than 2 mm in front of it
NEAR_M, FAR_M = 0.01, 3.0   # 01_collect's wrist projection (Env._render)


def wrist_buffers(env):
    """The wrist camera as 01_collect renders it, at the policy's size: (segmentation
    (H, W) of body ids, linear depth (H, W) in m, view (4, 4), projection (4, 4))."""
    C = import_stage("01_collect")
    p, size = env.p, env.image_size
    eye, target, up = env.wrist_view()
    view = p.computeViewMatrix(list(eye), list(target), list(up), physicsClientId=env.cid)
    proj = p.computeProjectionMatrixFOV(C.CAMERA_FOV_DEG, 1.0, NEAR_M, FAR_M, physicsClientId=env.cid)
    img = p.getCameraImage(size, size, view, proj, renderer=p.ER_TINY_RENDERER, shadow=0,
                           physicsClientId=env.cid, **env._light)
    seg = np.asarray(img[4], np.int64).reshape(size, size) & ((1 << 24) - 1)
    zbuf = np.asarray(img[3], np.float64).reshape(size, size)
    depth = FAR_M * NEAR_M / (FAR_M - (FAR_M - NEAR_M) * zbuf)
    # pybullet's matrices are column-major 16-lists
    return seg, depth, np.array(view).reshape(4, 4).T, np.array(proj).reshape(4, 4).T


def marks_seen(points, depth, view, proj):
    """Boolean (M,): which world points are inside the frame and not occluded."""
    size = depth.shape[0]
    h = np.c_[points, np.ones(len(points))] @ view.T          # camera coordinates
    dist = -h[:, 2]                                           # along the optical axis (m)
    clip = h @ proj.T
    ndc = clip[:, :2] / clip[:, 3:4]
    col = np.floor((ndc[:, 0] + 1) / 2 * size).astype(int)
    row = np.floor((1 - ndc[:, 1]) / 2 * size).astype(int)
    inside = (dist > 0) & (col >= 0) & (col < size) & (row >= 0) & (row < size)
    seen = np.zeros(len(points), bool)
    i = np.flatnonzero(inside)
    seen[i] = depth[row[i], col[i]] > dist[i] - DEPTH_TOL_M
    return seen


def ink_bodies(task):
    """Body ids that hold marks still inked (tasks/erase.EraseTask._draw_marks: each
    group's first body is its ink, when it has any)."""
    E = sys.modules[type(task).__module__]
    out = []
    for g, bodies in enumerate(task._mark_bodies):
        ids = np.arange(g * E.MARKS_PER_BODY, min((g + 1) * E.MARKS_PER_BODY, len(task.erased)))
        if bodies and (~task.erased[ids]).any():
            out.append(bodies[0])
    return out


def replay(task_name, seed, image_size):
    """The expert on `seed`, its frame at every step -> dict per seed (module docstring)."""
    C = import_stage("01_collect")
    env = C.make_env(task_name, seed, image_size)
    obs = env.reset(seed)
    expert = env.expert()
    ink_px, seen, stage = [], [], []
    while env.status == "running":
        seg, depth, view, proj = wrist_buffers(env)
        ink_px.append(int(np.isin(seg, ink_bodies(env.task)).sum()))
        seen.append(float(marks_seen(env.task.marks_world, depth, view, proj).mean()))
        pos, quat, grip, _ = expert.act(obs)
        stage.append(expert.stage)
        obs = env.step(pos, quat, grip)
    status = env.status
    env.close()
    stage = np.array(stage)
    lift = int(np.argmax(stage == "retreat")) if (stage == "retreat").any() else None
    ink = np.flatnonzero(np.array(ink_px) > 0)
    last_ink = int(ink[ink < lift].max()) if lift is not None and (ink < lift).any() else None
    return dict(seed=seed, status=status, lift=lift,
                ink_free_before_lift=None if last_ink is None else lift - last_ink - 1,
                seen_at_lift=None if lift is None else seen[lift],
                seen_median=float(np.median(seen)))


def parse_seeds(text):
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--task", default="erase", help="erase (or a fork's variant of it)")
    ap.add_argument("--seeds", default="5000-5019", help="seeds: 5000-5019 or 1,2,3")
    ap.add_argument("--image-size", type=int, default=80, help="the policy's frame size (px)")
    args = ap.parse_args(argv)
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError:
        raise SystemExit(f"error: --seeds {args.seeds!r}: expected e.g. 5000-5019 or 1,2,3")
    C = import_stage("01_collect")
    try:
        C.task_class(args.task)
    except ValueError as e:
        raise SystemExit(f"error: --task: {e}")
    rows = []
    print(f"{args.task}: seed, outcome, ink-free frames before the lift, marks seen at the lift")
    for s in seeds:
        r = replay(args.task, s, args.image_size)
        rows.append(r)
        at_lift = "-" if r["seen_at_lift"] is None else f"{r['seen_at_lift']:.0%}"
        print(f"  {s}  {r['status']:8s}  {r['ink_free_before_lift']!s:>4}  {at_lift:>5}"
              f"  (median over the episode {r['seen_median']:.0%})", flush=True)
    free = np.array([r["ink_free_before_lift"] for r in rows if r["ink_free_before_lift"] is not None])
    seen = np.array([r["seen_at_lift"] for r in rows if r["seen_at_lift"] is not None])
    if len(free):
        print(f"ink-free frames before the lift: median {np.median(free):.0f} (range {free.min()}-"
              f"{free.max()}); {np.sum(free >= 8)} of {len(free)} seeds at least 8 (the window)")
        print(f"marks seen at the lift: median {np.median(seen):.0%} (range {seen.min():.0%}-{seen.max():.0%})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
