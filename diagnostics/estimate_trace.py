"""In a failing connector rollout, does the frozen encoder still say where the socket is?

The connector policy's failures stall about 8 mm off in x, 10-20 mm above the seat, and
walk outward until the force abort (docs/notebook/connector.md, 2026-12-23). On the
demonstrations the frozen encoder's offset read-out does not fade with height
(diagnostics/encoder_height.py), but the demonstrations never are 8 mm off that low, so
that test cannot say what the features do in the failure state. This tool runs the
policy in closed loop on the given seeds, exactly as 04_rollout does (its Episode, batch
1), and at every control step reads the same height-affine read-out, fitted on the
training demonstrations' approach frames as encoder_height.py fits it, off the frame the
policy has just been given, with the TCP's height above the scene's seat (the socket's
top plus the demonstrations' mean seated TCP height over it). Beside it, the true offset (the socket's xy, rebuilt from the
scene, minus the TCP's, corrected by the demonstrations' mean seated TCP-to-socket
offset) and the policy's commanded lateral lead (target minus TCP). Privileged scene
state, for diagnosis only: the policy never sees it.

  estimate follows truth, lead does not:  the features say where the socket is and the
                                          policy downstream of them does not act on it;
  estimate stays near 0 while truth grows: the features extrapolate badly off the
                                          demonstrations' states.

Per seed it prints the outcome, a table per band of the TCP's height above the
seat (true x, estimated x, commanded lead x, all mm, and the TCP's x velocity, mm/s; means
over the band's steps), the slope of the estimate on the truth over the whole approach,
and the last steps one by one.

Run (about 30 s a seed on one core, plus about 1 min for the read-out's fit):
    .venv/bin/python diagnostics/estimate_trace.py --ckpt runs/connector_sota/ckpt.pt \
        --data data/connector/dataset.npz --seeds 5004,5009
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from lib import import_stage                           # noqa: E402
from diagnostics.encoder_height import BANDS_MM, fit_readout, mean_tokens  # noqa: E402
from diagnostics.erase_visibility import parse_seeds  # noqa: E402

SEAT_OFFSET_EPISODES = 20     # demonstrations rebuilt to measure the seated TCP-to-socket offset


def traced_episode(ro, policy, normalizer, ckpt, seed, settings, readout):
    """One closed-loop episode (04_rollout.Episode, batch 1) -> (result, trace): per control
    step tcp (m), target (commanded, m), socket (xyz, m), h (the TCP's height above where a
    demonstration's TCP ends in this scene, mm), est (the read-out's offset, mm).
    readout: fit_readout's dict plus seat_mm, the seated TCP minus the socket (xyz, mm)."""
    from lib.camera import target_xyz

    trace = []

    def observe(ep, obs):
        tcp = np.asarray(obs["tcp_pos"], float)
        frame = ep.runner.window.frames()[-1:]                # what the policy was just given
        socket = np.asarray(target_xyz(ep.env), float)
        h_mm = 1000.0 * (tcp[2] - socket[2]) - readout["seat_mm"][2]   # above the seat
        trace.append(dict(
            tcp=tcp.copy(), target=np.asarray(ep.env.commanded()[0], float).copy(),
            socket=socket, h=h_mm, t=float(ep.env.t),
            est=readout["predict"](mean_tokens(policy, np.asarray(frame)), [h_mm])[0]))

    ep = ro.Episode(policy, normalizer, ckpt, seed, settings["n_infer"], settings["n_action"],
                    settings["timeout_s"], task=settings["task"], observe=observe)
    try:
        out = ep.run()
    finally:
        ep.close()
    return out, trace


def summarize(trace, seat_mm, bands=BANDS_MM):
    """Per step: h (mm above the seat), true, est and lead x/y (mm), the TCP's x velocity
    vx (mm/s); per band their means in x; and the slope of est on true (x) over all steps above 2 mm. -> dict."""
    tcp = np.array([t["tcp"] for t in trace])
    h = np.array([t["h"] for t in trace])
    true = 1000.0 * (np.array([t["socket"] for t in trace])[:, :2] - tcp[:, :2]) + seat_mm[:2]
    est = np.array([t["est"] for t in trace])
    lead = 1000.0 * (np.array([t["target"] for t in trace])[:, :2] - tcp[:, :2])
    # the TCP's x velocity (mm/s), from each step to the next (the last step: 0)
    t = np.array([s["t"] for s in trace])
    vx = np.r_[1000.0 * np.diff(tcp[:, 0]) / np.maximum(np.diff(t), 1e-9), 0.0]
    rows = []
    for lo, hi in zip(bands[:-1], bands[1:]):
        m = (h >= lo) & (h < hi)
        if m.any():
            rows.append(dict(lo=lo, hi=hi, n=int(m.sum()), true_x=float(true[m, 0].mean()),
                             est_x=float(est[m, 0].mean()), lead_x=float(lead[m, 0].mean()),
                             vx=float(vx[m].mean())))
    a = h > 2.0
    tx = true[a, 0] - true[a, 0].mean()
    slope = float((tx * (est[a, 0] - est[a, 0].mean())).mean() / (tx ** 2).mean()) \
        if a.sum() > 2 and (tx ** 2).mean() > 0 else float("nan")
    return dict(h=h, true=true, est=est, lead=lead, vx=vx, bands=rows, slope=slope)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--ckpt", required=True, help="a connector checkpoint of 03_train (frozen encoder)")
    ap.add_argument("--data", required=True, help="the dataset.npz it was trained on (02_preprocess)")
    ap.add_argument("--seeds", default="5004,5009", help="seeds: 5000-5009 or 1,2,3")
    ap.add_argument("--train-episodes", type=int, default=170, help="episodes to fit the read-out on")
    ap.add_argument("--lam", type=float, default=1.0, help="ridge penalty, as encoder_height.py's")
    ap.add_argument("--last", type=int, default=8, help="steps to print before the end")
    args = ap.parse_args(argv)
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError:
        raise SystemExit(f"error: --seeds {args.seeds!r}: expected e.g. 5000-5009 or 1,2,3")
    import torch
    torch.set_num_threads(1)
    ro, pre = import_stage("04_rollout"), import_stage("02_preprocess")
    from lib import vision_probe as V
    from lib.eval_files import load_checkpoint
    try:
        policy, normalizer, ckpt, _ = load_checkpoint(args.ckpt)
    except ro.RolloutError as e:
        raise SystemExit(f"error: {e}")
    try:
        ds = pre.load_dataset(args.data)
    except pre.PreprocessError as e:
        raise SystemExit(f"error: --data: {e}")
    if ds.meta.get("task", ckpt["task"]) != ckpt["task"]:
        raise SystemExit(f"error: --data {args.data}: task '{ds.meta.get('task')}', "
                         f"the checkpoint's is '{ckpt['task']}'")
    train_eps, _ = V.split_episodes(ds, args.train_episodes)
    readout = fit_readout(policy, ds, train_eps, args.lam)
    some = train_eps[:SEAT_OFFSET_EPISODES]
    sockets = V.target_positions(ds, some, dims=3)
    seat_mm = 1000.0 * np.mean([ds.tcp_pos[np.flatnonzero(ds.episode == e)[-1]] - sockets[e]
                                for e in some], axis=0)
    readout["seat_mm"] = seat_mm
    print(f"read-out fitted on {len(readout['y_train'])} approach frames of {len(train_eps)} "
          f"demonstrations; seated TCP - socket x {seat_mm[0]:+.2f} y {seat_mm[1]:+.2f} "
          f"z {seat_mm[2]:+.2f} mm (mean of {len(some)}); true offset = socket - TCP + that")
    settings = dict(task=ckpt["task"], n_infer=int(policy.cfg.N_infer),
                    n_action=ro.task_n_action(ckpt["task"]), timeout_s=import_stage("01_collect").TIMEOUT_S)
    for s in seeds:
        out, trace = traced_episode(ro, policy, normalizer, ckpt, s, settings, readout)
        r = summarize(trace, seat_mm)
        print(f"seed {s}: {out['reason']} at {out['time_s']:.2f} s, {len(trace)} steps; "
              f"slope of the estimate on the truth in x (above 2 mm) {r['slope']:.2f}")
        print("   height (mm)   steps   true x   estimate x   lead x (mm)   TCP vx (mm/s), means")
        for b in r["bands"]:
            hi = "up" if b["hi"] > 1e8 else f"{b['hi']:.0f}"
            print(f"   {b['lo']:4.0f}-{hi:<4}    {b['n']:5d}   {b['true_x']:+6.2f}   "
                  f"{b['est_x']:+9.2f}   {b['lead_x']:+8.2f}   {b['vx']:+10.2f}")
        for k in range(max(0, len(trace) - args.last), len(trace)):
            print(f"     step {k:4d}  h {r['h'][k]:6.2f}  true x {r['true'][k, 0]:+6.2f} "
                  f"y {r['true'][k, 1]:+6.2f}  est x {r['est'][k, 0]:+6.2f} y {r['est'][k, 1]:+6.2f}"
                  f"  lead x {r['lead'][k, 0]:+5.2f} y {r['lead'][k, 1]:+5.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
