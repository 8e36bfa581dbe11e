"""The experiments of paper Sec. VII-B on `peg`, as one resumable command.

Every policy is trained on the same demonstrations (the dataset reproduce.sh builds) and
evaluated on the same held-out seeds SEED .. SEED+EPISODES-1. Seed s gives the same
scene to every checkpoint and condition (01_collect), so any two conditions are paired
seed by seed and compared with the exact McNemar test (tools/stats.py).

  trainings (03_train, --preset quick unless --preset), in RUNS/:
      peg_sota, peg_ca, peg_concat               all three inputs (reproduce.sh's folders)
      peg_concat_mask_pose, peg_concat_mask_force, peg_concat_mask_force_pose
                                                 zero-masked in training (03_train --mask)
  1 fusion         sota, ca, concat                                  RUN/eval
  2 ablation       concat full / no pose / no F/T / vision only, each evaluated with its
                   training mask; SO-TA with image, force or pose zero-masked at
                   evaluation only (04_rollout --mask)                RUN/eval[_mask_X]
  3 perturbation   SO-TA and concat under light, distractor, occlusion alone and all
                   combined, no retraining (04_rollout --perturb), beside their clean
                   evaluation                                        RUN/eval_perturb_X
  4 interpretability  05_explain's leave-one-out modal ratios (eq. modal_ratio) on the
                   first K validation demonstrations (never trained on) with the SO-TA
                   checkpoint; per phase, the mean share and its spread over episodes
  5 report         RUNS/experiments/: experiments.md and experiments.json (every rate
                   with its Wilson 95% interval, the paper's number beside it, McNemar of
                   every pair within each experiment), fusion.png, ablation.png,
                   perturbation.png (lib/report.plot_eval: bars + success-time KDE),
                   interpretability.png, perturbation_sheet.png (tools/perturb_sheet.py),
                   videos/ (one success and one failure per experiment where one exists,
                   replayed with 04_rollout's recording path, the one behind --video);
                   explain/EPISODE.json, interpretability.json, videos.json and
                   perturbation_sheet.json keep what is done for the next run

Resumable: a training whose meta.json says it reached its total steps is skipped (else
03_train --resume continues it); an evaluation whose results.jsonl holds every seed for
the same checkpoint step is skipped (else 04_rollout resumes it seed by seed); explained
episodes and videos are kept on disk. The report is rewritten after each experiment, so a
killed run leaves a partial report. Stages run in this process through their main(argv),
the same code path as their command lines.

Run (knobs default to reproduce.sh's environment variables, flags override them):
    bash reproduce.sh experiments
    .venv/bin/python tools/experiments.py --data data/peg/dataset.npz --runs runs \\
        --episodes 200 --seed 1000 --workers 2 [--only fusion,ablation] [--dry-run]
    .venv/bin/python tools/experiments.py --report-only      # tables/figures from disk
prints one line per training and evaluation (skipped, or the stage command it runs), then
each experiment's rates next to the paper's and the McNemar pairs with p < 0.05. Wall time
of the full set (6 trainings, 17 evaluations of 200 seeds) on 2 cores: about 4 h alone
beyond the main job (a training about 29 min, an evaluation about 5 min, measured by
stage; docs/usage.md, "Experiments"), so it is built to be stopped and resumed.
"""
import argparse
import dataclasses
import datetime
import json
import os
import shlex
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from lib import import_stage as _stage  # noqa: E402
from lib import report, run_command  # noqa: E402
from lib.checkpoint import CheckpointError, load_policy  # noqa: E402
from lib.dataset_files import source_episode  # noqa: E402
from lib.files import atomic_savez, atomic_write, atomic_write_json, pyplot, save_figure  # noqa: E402
from lib.video import write_rollout_video  # noqa: E402
from tools import perturb_sheet, stats  # noqa: E402

EXPERIMENTS = ("fusion", "ablation", "perturbation", "explain")
EXPLAIN_EPISODES = 20           # validation demonstrations explained (200 demos x 10% val)
SHEET_SEEDS = 3                 # rows of the perturbation contact sheet (first eval seeds)
ALPHA = 0.05                    # significance level the report marks (no correction; the
                                # Bonferroni threshold per experiment is printed beside it)


class ExperimentError(Exception):
    """Bad input or a failed stage: main() prints it as one line and exits 2."""


# ---------------------------------------------------------------------------------------
# The plan: trainings and evaluation conditions
# ---------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Training:
    fusion: str
    mask: tuple = ()            # zero-masked in training (03_train --mask), sorted

    def name(self, task):
        """reproduce.sh's folder names: peg_sota; masked runs add _mask_force_pose."""
        return f"{task}_{self.fusion}" + (f"_mask_{'_'.join(self.mask)}" if self.mask else "")


@dataclasses.dataclass(frozen=True)
class Condition:
    key: str                    # unique within its experiment
    label: str                  # tables and figures
    training: Training
    eval_mask: tuple = ()       # zero-masked at evaluation (04_rollout --mask), sorted
    perturb: tuple = ()         # 04_rollout --perturb, in 01_collect.PERTURBATIONS order
    paper_pct: float = None     # the paper's success rate (%), Sec. VII-B
    paper_k: int = None         # ... and its count where the paper gives one
    paper_n: int = None

    def eval_name(self, suffix=""):
        """eval, eval_mask_force, eval_perturb_light (reproduce.sh baselines' names). The
        training mask is the checkpoint's own, so it does not enter the name."""
        extra = [m for m in self.eval_mask if m not in self.training.mask]
        name = "eval" + (f"_mask_{'_'.join(extra)}" if extra else "")
        return name + (f"_perturb_{'_'.join(self.perturb)}" if self.perturb else "") + suffix


SOTA, CA, CONCAT = Training("sota"), Training("ca"), Training("concat")


def build_plan(task="peg"):
    """{experiment: [Condition]}. The order of each list is the order of the tables and
    bars, and the video of an outcome comes from the first condition that has one. The
    paper reports these success rates for the peg only (Sec. VII-B), so on another task
    its conditions carry no paper number."""
    perturbations = tuple(_stage("01_collect").PERTURBATIONS)
    full = ("force", "image", "pose")
    plan = {
        # Sec. VII-B "Fusion-method comparison": ~200 rollouts each.
        "fusion": [
            Condition("sota", "SO-TA", SOTA, paper_pct=100.0),
            Condition("ca", "cross-attention", CA, paper_pct=93.0),
            Condition("concat", "concatenation", CONCAT, paper_pct=99.5),
        ],
        # Sec. VII-B "Modality ablation": concat, zero-masked in training and rollouts.
        "ablation": [
            Condition("concat_full", "concat, full", CONCAT, paper_pct=99.5),
            Condition("concat_no_pose", "concat, no pose", Training("concat", ("pose",)),
                      eval_mask=("pose",), paper_pct=97.5),
            Condition("concat_no_ft", "concat, no F/T", Training("concat", ("force",)),
                      eval_mask=("force",), paper_pct=85.6),
            Condition("concat_vision_only", "concat, vision only",
                      Training("concat", ("force", "pose")), eval_mask=("force", "pose"),
                      paper_pct=81.9),
        ] + [Condition(f"sota_eval_no_{m}", f"SO-TA, {m} masked at eval", SOTA, eval_mask=(m,))
             for m in full],
        # Sec. VII-B "Generalization under visual perturbation": all three at once,
        # 200 rollouts per method; the single perturbations and the clean runs are ours
        # (the clean paper numbers are the fusion comparison's).
        "perturbation": [
            Condition("sota_all", "SO-TA, all perturbations", SOTA, perturb=perturbations,
                      paper_pct=82.5, paper_k=165, paper_n=200),
            Condition("concat_all", "concat, all perturbations", CONCAT, perturb=perturbations,
                      paper_pct=43.5, paper_k=87, paper_n=200),
        ] + [Condition(f"{t.fusion}_{p}", f"{'SO-TA' if t is SOTA else 'concat'}, {p}", t,
                       perturb=(p,)) for t in (SOTA, CONCAT) for p in perturbations] + [
            Condition("sota_clean", "SO-TA, clean", SOTA, paper_pct=100.0),
            Condition("concat_clean", "concat, clean", CONCAT, paper_pct=99.5),
        ],
    }
    for conds in plan.values():
        assert len({c.key for c in conds}) == len(conds)
    if task != "peg":
        plan = {exp: [dataclasses.replace(c, paper_pct=None, paper_k=None, paper_n=None)
                      for c in conds] for exp, conds in plan.items()}
    return plan


def trainings_needed(plan, only):
    out = []
    for exp in only:
        for c in plan.get(exp, []):
            if c.training not in out:
                out.append(c.training)
    if "explain" in only and SOTA not in out:
        out.insert(0, SOTA)
    return out


# ---------------------------------------------------------------------------------------
# Status on disk (what is complete) and running the stages
# ---------------------------------------------------------------------------------------
def _read_json(path):
    with open(path) as f:
        return json.load(f)


def training_status(run_dir, steps=None):
    """('complete' | 'partial' | 'todo', step or None). Complete: ckpt.pt and meta.json
    at the run's total steps (and that total is --steps where --steps is given)."""
    meta_path = os.path.join(run_dir, "meta.json")
    if not (os.path.exists(os.path.join(run_dir, "ckpt.pt")) and os.path.exists(meta_path)):
        return "todo", None
    meta = _read_json(meta_path)
    step, total = int(meta["step"]), int(meta["info"]["total_steps"])
    if step >= total and (steps is None or total == int(steps)):
        return "complete", step
    return "partial", step


def eval_status(out_dir, seeds, ckpt_step, expect):
    """('complete' | 'partial' | 'stale' | 'other settings' | 'todo', seeds done). Stale:
    the folder holds results of another checkpoint step; other settings: its
    eval_config.json differs from `expect` (a dict of eval_config fields). 04_rollout
    refuses to add to either, with a message naming the difference."""
    res = os.path.join(out_dir, "results.jsonl")
    cfg_path = os.path.join(out_dir, "eval_config.json")
    if not (os.path.exists(res) and os.path.exists(cfg_path)):
        return "todo", 0
    done = {r["seed"] for r in _stage("04_rollout").read_results(res)} & set(seeds)
    cfg = _read_json(cfg_path)
    if cfg.get("ckpt_step") != ckpt_step:
        return "stale", len(done)
    if any(cfg.get(k) != v for k, v in expect.items()):
        return "other settings", len(done)
    summary = os.path.join(out_dir, "summary.json")
    if (len(done) == len(seeds) and os.path.exists(summary)
            and os.path.getmtime(summary) >= os.path.getmtime(res)):
        return "complete", len(done)
    return "partial", len(done)


def call_stage(module, argv, what):
    """Run a stage's command line in this process; a non-zero exit is an ExperimentError
    naming the command, so a rerun can pick up from there."""
    try:
        rc = module.main(argv)
    except SystemExit as e:
        rc = e.code
    if rc not in (None, 0):
        msg = f": {rc}" if isinstance(rc, str) else f" (exit {rc})"
        raise ExperimentError(f"{what} failed{msg}; command: {module.__name__}.py "
                              f"{shlex.join(argv)}")


class Runner:
    """Paths, knobs and the skip-or-run logic of every training and evaluation."""

    def __init__(self, args):
        self.args = args
        self.data = args.data
        if not os.path.isfile(self.data):
            raise ExperimentError(f"--data {self.data}: no such dataset (bash reproduce.sh "
                                  f"builds it; or 01_collect.py then 02_preprocess.py)")
        try:
            self.meta = _stage("02_preprocess").load_dataset(self.data).meta
        except _stage("02_preprocess").PreprocessError as e:
            raise ExperimentError(str(e))
        self.task = self.meta.get("task") or "peg"
        self.runs = args.runs
        self.out = args.report_dir or os.path.join(self.runs, "experiments")
        self.seeds = list(range(args.seed, args.seed + args.episodes))
        parts = []
        if args.timeout is not None:
            parts.append(f"timeout{args.timeout:g}s")
        if args.n_infer is not None:
            parts.append(f"ninfer{args.n_infer}")
        # Non-default evaluation settings get their own folders: 04_rollout refuses to
        # mix settings in one folder, and reproduce.sh's folders stay reusable.
        self.suffix = "".join("_" + p for p in parts)

    # -- paths
    def run_dir(self, t):
        return os.path.join(self.runs, t.name(self.task))

    def eval_dir(self, c):
        return os.path.join(self.run_dir(c.training), c.eval_name(self.suffix))

    def ckpt_step(self, t):
        meta = os.path.join(self.run_dir(t), "meta.json")
        return int(_read_json(meta)["step"]) if os.path.exists(meta) else None

    # -- training
    def train_argv(self, t):
        a = self.args
        argv = ["--data", self.data, "--fusion", t.fusion, "--mask", ",".join(t.mask) or "none",
                "--preset", a.preset, "--out", self.run_dir(t), "--resume"]
        for flag, v in (("--steps", a.steps), ("--batch-size", a.batch_size),
                        ("--model-json", a.model_json), ("--threads", a.train_threads),
                        ("--init-encoder", a.init_encoder), ("--feature-cache", a.feature_cache),
                        ("--start-weight", a.start_weight)):
            if v is not None:
                argv += [flag, str(v)]
        # the task's recipe (reproduce.sh's TRAIN_FLAGS) for every fusion and mask alike,
        # so that the conditions differ only in what each experiment varies
        argv += ["--freeze-encoder"] if a.freeze_encoder else []
        return argv + (["--no-progress"] if a.quiet else [])

    def train(self, t):
        name = t.name(self.task)
        state, step = training_status(self.run_dir(t), self.args.steps)
        if state == "complete":
            print(f"[train] {name}: complete (step {step}), skipped")
            return
        self.launch("03_train", self.train_argv(t), f"[train] {name}: {state}"
                    f"{'' if step is None else f' at step {step}'}", f"training {name}")

    # -- evaluation
    def eval_argv(self, c):
        a = self.args
        argv = ["--ckpt", os.path.join(self.run_dir(c.training), "ckpt.pt"),
                "--episodes", str(a.episodes), "--seed", str(a.seed), "--workers", str(a.workers),
                "--out", self.eval_dir(c)]
        if c.eval_mask:
            argv += ["--mask", ",".join(c.eval_mask)]
        if c.perturb:
            argv += ["--perturb", ",".join(c.perturb)]
        for flag, v in (("--timeout", a.timeout), ("--n-infer", a.n_infer), ("--n-sim", a.n_sim)):
            if v is not None:
                argv += [flag, str(v)]
        return argv + (["--quiet"] if a.quiet else [])

    def expected(self, c):
        """The eval_config.json fields this condition's folder must hold (the mask is the
        checkpoint's plus the evaluation's, as 04_rollout records it)."""
        a, ro = self.args, _stage("04_rollout")
        exp = {"perturb": list(c.perturb), "cutoff_s": None,
               "n_action": ro.task_n_action(self.task),
               "mask": sorted(set(c.training.mask) | set(c.eval_mask)),
               "timeout_s": float(a.timeout if a.timeout is not None
                                  else _stage("01_collect").TIMEOUT_S)}
        if a.n_infer is not None:
            exp["n_infer"] = a.n_infer
        return exp

    def evaluate(self, exp, c, seen):
        d = self.eval_dir(c)
        rel = os.path.relpath(d, self.runs)
        if d in seen:
            print(f"[eval] {exp}/{c.key}: {rel} (evaluated above as {seen[d]})")
            return
        seen[d] = f"{exp}/{c.key}"
        state, n = eval_status(d, self.seeds, self.ckpt_step(c.training), self.expected(c))
        if state == "complete":
            print(f"[eval] {exp}/{c.key}: {rel} complete ({n}/{len(self.seeds)} seeds), skipped")
            return
        self.launch("04_rollout", self.eval_argv(c),
                    f"[eval] {exp}/{c.key}: {rel} {state} ({n}/{len(self.seeds)} seeds)",
                    f"evaluation {exp}/{c.key}")

    def launch(self, stage, argv, line, what):
        """Print the stage command after `line`, then run it (not with --dry-run)."""
        print(f"{line}: {stage}.py {shlex.join(argv)}", flush=True)
        if not self.args.dry_run:
            call_stage(_stage(stage), argv, what)

    def records(self, c):
        """This condition's records on the wanted seeds (seed order), or None if absent."""
        path = os.path.join(self.eval_dir(c), "results.jsonl")
        if not os.path.exists(path):
            return None
        wanted = set(self.seeds)
        recs = [r for r in _stage("04_rollout").read_results(path) if r["seed"] in wanted]
        return sorted(recs, key=lambda r: r["seed"]) or None


# ---------------------------------------------------------------------------------------
# Interpretability: 05_explain over many held-out episodes
# ---------------------------------------------------------------------------------------
def validation_episodes(meta, data_path):
    """The dataset's validation episode files (02_preprocess meta, never trained on),
    found from any working folder (lib.dataset_files.source_episode)."""
    return [source_episode(meta, data_path, p) for p in meta.get("val_episodes", [])]


def explain_episodes(ckpt_path, episodes, out_dir, progress=False, task=None):
    """05_explain.explain_episode on each episode, its per-phase statistics
    (05_explain.phase_stats) cached in out_dir/EPISODE.json for this checkpoint step, and
    per phase the mean frame and the mean eq. (heatmap) in out_dir/EPISODE_maps.npz
    (none for concat). -> [per-episode dict(episode, frames, phases, maps)]."""
    ex, pre = _stage("05_explain"), _stage("02_preprocess")
    os.makedirs(out_dir, exist_ok=True)
    policy = normalizer = ckpt = None
    step = int(_read_json(os.path.join(os.path.dirname(ckpt_path), "meta.json"))["step"])
    out = []
    for ep in episodes:
        cache = os.path.join(out_dir, os.path.splitext(os.path.basename(ep))[0] + ".json")
        if os.path.exists(cache):
            doc = _read_json(cache)
            if doc.get("ckpt_step") == step and "maps" in doc:
                out.append(doc)
                continue
        if policy is None:
            try:
                policy, normalizer, ckpt = load_policy(ckpt_path, device="cpu", use_ema=True)
            except CheckpointError as e:
                raise ExperimentError(str(e))
        try:
            arrays, meta = pre.read_episode(ep)
        except pre.PreprocessError as e:
            raise ExperimentError(str(e))
        expl = ex.explain_episode(policy, normalizer, arrays, ckpt.get("image_size"),
                                  progress=progress)
        doc = {"episode": ep, "ckpt": ckpt_path, "ckpt_step": step, "fusion": policy.fusion,
               "frames": int(len(expl.frames)), "success": bool(meta.get("success", True)),
               "phases": ex.phase_stats(expl.ratios, expl.phase, expl.zeta, task=task),
               "maps": None}
        if expl.heat is not None:
            phases = sorted(set(expl.phase.tolist()))
            maps = os.path.splitext(cache)[0] + "_maps.npz"
            atomic_savez(maps, phase=np.array(phases),
                         rgb_mean=np.stack([expl.frames[expl.phase == p].mean(0) for p in phases]),
                         heat_mean=np.stack([expl.heat[expl.phase == p].mean(0) for p in phases]))
            doc["maps"] = os.path.basename(maps)
        _write_json(cache, doc)
        out.append(doc)
    return out


def aggregate_phases(per_episode):
    """Per phase (in task order) and modality: the mean over episodes of each episode's
    mean share, its spread over episodes (sample sd, min, max), and the frame-weighted
    mean over all frames. Shares are fractions in [0, 1]."""
    ex = _stage("05_explain")
    names = []
    for doc in per_episode:
        names += [n for n in doc["phases"] if n not in names]
    names.sort(key=lambda n: _phase_index(per_episode, n))
    out = {}
    for name in names:
        eps = [doc["phases"][name] for doc in per_episode if name in doc["phases"]]
        frames = np.array([e["frames"] for e in eps], float)
        row = {"episodes": len(eps), "frames": int(frames.sum())}
        for m in ex.MODALITIES:
            means = np.array([e[m]["mean"] for e in eps], float)
            row[m] = {"mean": float(means.mean()),
                      "sd": float(means.std(ddof=1)) if len(means) > 1 else None,
                      "min": float(means.min()), "max": float(means.max()),
                      "frame_weighted_mean": float((means * frames).sum() / frames.sum())}
        out[name] = row
    return out


def _phase_index(per_episode, name):
    for doc in per_episode:
        if name in doc["phases"]:
            return int(doc["phases"][name]["phase"])
    return 99


def plot_phase_shares(agg, per_episode, path, title="", task=None):
    """Grouped bars: per phase, each modality's mean share over episodes with its sd,
    each episode's mean as a dot, and the paper's value for the task as a black bar."""
    ex = _stage("05_explain")
    plt = pyplot()
    names = list(agg)
    fig, ax = plt.subplots(figsize=(1.9 * max(len(names), 2) + 2, 3.8))
    width = 0.26
    for j, m in enumerate(ex.MODALITIES):
        x = np.arange(len(names)) + (j - 1) * width
        mean = [100 * agg[n][m]["mean"] for n in names]
        sd = [100 * (agg[n][m]["sd"] or 0.0) for n in names]
        ax.bar(x, mean, width, yerr=sd, capsize=3, color=report.MODALITY_COLOURS[m], alpha=0.85,
               label=f"{m} (ours, mean +- sd over episodes)")
        for i, n in enumerate(names):
            pts = [100 * d["phases"][n][m]["mean"] for d in per_episode if n in d["phases"]]
            ax.plot(np.full(len(pts), x[i]), pts, ".", color="k", ms=3, alpha=0.5)
            paper = ex.paper_pct(task).get(n, {}).get(m)
            if paper is not None:
                ax.hlines(paper, x[i] - width / 2, x[i] + width / 2, colors="k", lw=2.5,
                          label="paper" if (i, j) == (0, 2) else None)
    ax.set_xticks(np.arange(len(names)))
    ax.set_xticklabels([f"{n}\n({agg[n]['episodes']} ep, {agg[n]['frames']} frames)"
                        for n in names], fontsize=8)
    ax.set_ylabel("share, eq. (modal_ratio) (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7, loc="upper right")
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


# ---------------------------------------------------------------------------------------
# Videos: one success and one failure per experiment
# ---------------------------------------------------------------------------------------
def replay_video(eval_dir, seed, stem, cache):
    """Rerun one seed of an evaluation with its own settings (eval_config.json) and
    record it (04_rollout.rollout_episode(record=True) + lib/video.write_rollout_video, what --video does).
    Rollouts are seeded per decision, so the replay should repeat the recorded episode;
    -> (path written, the replay's record)."""
    ro = _stage("04_rollout")
    cfg = _read_json(os.path.join(eval_dir, "eval_config.json"))
    key = (cfg["ckpt"], tuple(cfg["mask"]))
    if key not in cache:
        cache.clear()                       # one policy in memory at a time
        cache[key] = ro.load_checkpoint(cfg["ckpt"], cfg["task"], tuple(cfg["mask"]))
    policy, normalizer, ckpt, _ = cache[key]
    r = ro.rollout_episode(policy, normalizer, ckpt, int(seed), cfg["n_infer"], cfg["n_action"],
                           cfg["timeout_s"], tuple(cfg["perturb"]), record=True, task=cfg["task"],
                           use_cache=cfg["use_cache"], force_limit_n=cfg["force_limit_n"])
    return write_rollout_video(r.pop("frames"), stem), r


def record_videos(runner, exp, conds, videos, cache):
    """videos: the list kept in videos.json (updated in place). For each outcome, the
    first condition of the experiment with such an episode, at its lowest seed."""
    os.makedirs(os.path.join(runner.out, "videos"), exist_ok=True)
    for outcome in ("success", "failure"):
        pick = None
        for c in conds:
            recs = runner.records(c) or []
            hit = [r for r in recs if r["success"] == (outcome == "success")]
            if hit:
                pick = (c, hit[0])
                break
        if pick is None:
            print(f"[video] {exp} {outcome}: none among the evaluated episodes")
            continue
        c, rec = pick
        stem = os.path.join(runner.out, "videos", f"{exp}_{outcome}_{c.key}_seed{rec['seed']:05d}")
        step = runner.ckpt_step(c.training)
        old = [v for v in videos if v["experiment"] == exp and v["outcome"] == outcome]
        if old and old[0]["stem"] == os.path.basename(stem) and old[0].get("ckpt_step") == step \
                and os.path.exists(os.path.join(runner.out, old[0]["file"])):
            print(f"[video] {exp} {outcome}: {old[0]['file']} exists, skipped")
            continue
        if runner.args.dry_run:
            print(f"[video] {exp} {outcome}: would replay {c.key} seed {rec['seed']}")
            continue
        path, r = replay_video(runner.eval_dir(c), rec["seed"], stem + ".webm", cache)
        same = (r["reason"], r["steps"]) == (rec["reason"], rec["steps"])
        entry = {"experiment": exp, "outcome": outcome, "condition": c.key, "label": c.label,
                 "seed": rec["seed"], "stem": os.path.basename(stem), "ckpt_step": step,
                 "file": os.path.relpath(path, runner.out), "recorded_reason": rec["reason"],
                 "replay_reason": r["reason"], "replay_time_s": r["time_s"],
                 "reproduced": bool(same)}
        videos[:] = [v for v in videos if not (v["experiment"] == exp and v["outcome"] == outcome)]
        videos.append(entry)
        print(f"[video] {exp} {outcome}: {entry['file']} ({c.label}, seed {rec['seed']}, "
              f"replay {r['reason']} at {r['time_s']:.1f} s"
              f"{'' if same else '; DIFFERS from the evaluation: ' + rec['reason']})")


# ---------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------
def _pct(v):
    return "-" if v is None else f"{100 * v:.1f}%"


def _paper(c):
    if c.paper_pct is None:
        return "-"
    return f"{c.paper_pct:g}%" + (f" ({c.paper_k}/{c.paper_n})" if c.paper_k is not None else "")


def experiment_table(runner, exp, conds):
    """Rates of the conditions on disk, and McNemar of every pair of them."""
    rows, named = [], []
    for c in conds:
        recs = runner.records(c)
        row = {"key": c.key, "label": c.label, "folder": os.path.relpath(runner.eval_dir(c),
                                                                           runner.runs),
               "training": c.training.name(runner.task), "train_mask": list(c.training.mask),
               "eval_mask": list(c.eval_mask), "perturb": list(c.perturb),
               "paper_pct": c.paper_pct, "paper_k": c.paper_k, "paper_n": c.paper_n}
        if recs:
            s = _stage("04_rollout").summarize(recs)
            row.update(stats.rate(recs), success_time_median_s=s["success_time_median_s"],
                       failures=s["failures"])
            named.append((c.label, recs))
        else:
            row.update(k=None, n=0, rate=None, ci_low=None, ci_high=None, missing=True)
        rows.append(row)
    # labels "a" and "vs": "b" and "c" are McNemar's discordant counts
    pairs = [{"a": a, "vs": b, **m} for a, b, m in stats.pairwise(named)]
    return {"conditions": rows, "pairs": pairs}, named


# one colour per fusion in every figure, so that a bar reads the same across experiments
FUSION_COLORS = {"sota": "C0", "concat": "C1", "ca": "C2"}
LINE_STYLES = ["-", "--", ":", "-.", (0, (5, 1, 1, 1, 1, 1))]


def figure_order(exp, conds, named):
    """The bars of an experiment's figure, a colour per fusion (FUSION_COLORS). The
    perturbation experiment's stand condition by condition (clean, each perturbation
    alone, all together), the two fusions side by side, a line style per condition; the
    ablation's in the plan's order, grouped by fusion; the fusion comparison's as
    planned. -> (runs, styles) for lib.report.plot_eval."""
    by_label = {c.label: c for c in conds}
    fusion = [by_label[lab].training.fusion for lab, _ in named]
    if exp == "perturbation":
        singles = list(_stage("01_collect").PERTURBATIONS)

        def rank(c):                        # clean 0, each alone 1.., all of them last
            if not c.perturb:
                return 0
            if len(c.perturb) == 1:
                return 1 + singles.index(c.perturb[0])
            return 1 + len(singles)

        order = list(FUSION_COLORS)
        runs = sorted(named, key=lambda lr: (rank(by_label[lr[0]]),
                                             order.index(by_label[lr[0]].training.fusion)))
        ranks = [rank(by_label[lab]) for lab, _ in runs]
        return runs, [dict(color=FUSION_COLORS[by_label[lab].training.fusion], group=k,
                           linestyle=LINE_STYLES[k % len(LINE_STYLES)])
                      for (lab, _), k in zip(runs, ranks)]
    if exp == "ablation":
        within = [fusion[:i].count(f) for i, f in enumerate(fusion)]
        return named, [dict(color=FUSION_COLORS[f], group=f,
                            linestyle=LINE_STYLES[k % len(LINE_STYLES)])
                       for f, k in zip(fusion, within)]
    return named, [dict(color=FUSION_COLORS[f]) for f in fusion]


def phase_maps(per_episode, maps_dir):
    """Per phase (task order): the mean over episodes of each episode's mean frame and
    mean eq. (heatmap). -> [(name, episodes, rgb (S, S, 3) uint8, heat (h, w))]."""
    acc = {}
    for doc in per_episode:
        if not doc.get("maps"):
            continue
        with np.load(os.path.join(maps_dir, doc["maps"])) as z:
            for i, p in enumerate(z["phase"].tolist()):
                name = next(n for n, v in doc["phases"].items() if v["phase"] == p)
                a = acc.setdefault(name, [p, 0, 0.0, 0.0])
                a[1] += 1
                a[2] = a[2] + z["rgb_mean"][i]
                a[3] = a[3] + z["heat_mean"][i]
    return [(n, a[1], np.clip(np.rint(a[2] / a[1]), 0, 255).astype(np.uint8), a[3] / a[1])
            for n, a in sorted(acc.items(), key=lambda kv: kv[1][0])]


def plot_phase_maps(maps, path, title=""):
    """Top row: each phase's mean wrist frame over the episodes; bottom row: the mean
    eq. (heatmap) over it, each on its own colour scale (the vision weight w_vision
    changes several-fold between phases and would otherwise hide where within the
    image the weight goes); the panel gives the scale's range."""
    plt = pyplot()
    fig, axes = plt.subplots(2, len(maps), figsize=(2.3 * len(maps) + 0.4, 5.1), squeeze=False)
    for j, (name, n, rgb, heat) in enumerate(maps):
        lo, hi = report.heat_range(heat)
        axes[0, j].imshow(rgb, interpolation="nearest")
        axes[0, j].set_title(f"{name} ({n} ep)", fontsize=9)
        axes[1, j].imshow(report.overlay_heatmap(rgb, heat, hi, vmin=lo), interpolation="nearest")
        mid = 0.5 * (lo + hi)
        axes[1, j].set_xlabel(f"{mid:.2g} +- {100 * (hi - lo) / max(2 * mid, 1e-12):.1f}% "
                              f"(blue-red)", fontsize=7)
        for ax in axes[:, j]:
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0, 0].set_ylabel("mean frame", fontsize=9)
    axes[1, 0].set_ylabel("mean w_vision zeta\n(eq. heatmap)", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


PAPER_FIGURE = {"peg": "Sec. VII-B, Fig. peg_explain",
                "erase": "the erasing section, Fig. erase_explain (retreat only: the text "
                         "gives no other number)"}


def interpretability_markdown(interp):
    ex = _stage("05_explain")
    lines = [f"Checkpoint `{interp['ckpt']}` (step {interp['ckpt_step']}), "
             f"{interp['n_episodes']} validation demonstration(s), never trained on (asked for "
             f"{interp['asked']}). Shares of eq. (modal_ratio) in percent, per phase: the mean "
             f"over episodes of each episode's mean, (sd over episodes), [min-max over "
             f"episodes]; paper = {PAPER_FIGURE.get(interp.get('task') or 'peg', '-')}.", "",
             "| phase | episodes | frames | " + " | ".join(f"{m} ours | {m} paper"
                                                        for m in ex.MODALITIES) + " |",
             "|---|---|---|" + "---|---|" * len(ex.MODALITIES)]
    for name, row in interp["phases"].items():
        cells = [name, str(row["episodes"]), str(row["frames"])]
        for m in ex.MODALITIES:
            r = row[m]
            sd = "-" if r["sd"] is None else f"{100 * r['sd']:.1f}"
            cells.append(f"{100 * r['mean']:.1f} ({sd}) [{100 * r['min']:.1f}-{100 * r['max']:.1f}]")
            paper = ex.paper_pct(interp.get("task")).get(name, {}).get(m)
            cells.append("-" if paper is None else f"{paper:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def experiment_markdown(title, exp, conds, table, fig, sheet, videos):
    """The report's section of one experiment: its rates table, the McNemar pairs, its
    figure, the perturbation sheet and its videos (markdown lines)."""
    md = [f"## {title}", "",
          "| condition | folder | ours | 95% Wilson | paper | median success time (s) "
          "| failures (force / timeout) |", "|---|---|---|---|---|---|---|"]
    for r in table["conditions"]:
        c = next(c for c in conds if c.key == r["key"])
        if r.get("missing"):
            md.append(f"| {r['label']} | `{r['folder']}` | not run | | {_paper(c)} | | |")
            continue
        f = r["failures"]
        t = r["success_time_median_s"]
        md.append(f"| {r['label']} | `{r['folder']}` | {r['k']}/{r['n']} = {_pct(r['rate'])} "
                  f"| {_pct(r['ci_low'])}-{_pct(r['ci_high'])} | {_paper(c)} "
                  f"| {'-' if t is None else f'{t:.1f}'} | {f.get('force', 0)} / "
                  f"{f.get('timeout', 0)} |")
    if table["pairs"]:
        m = len(table["pairs"])
        md += ["", f"McNemar, {m} pairs (Bonferroni threshold {ALPHA / m:.2g}):", "",
               "| A | B | paired seeds | b (A only) | c (B only) | exact p |",
               "|---|---|---|---|---|---|"]
        for p in table["pairs"]:
            star = " *" if p["p"] < ALPHA else ""
            md.append(f"| {p['a']} | {p['vs']} | {p['n_paired']} | {p['b']} | {p['c']} "
                      f"| {stats.fmt_p(p['p'])}{star} |")
        if any(p["p"] < ALPHA for p in table["pairs"]):
            md += ["", f"\\* p < {ALPHA:g}."]
    if fig:
        md += ["", f"![{exp}]({fig})"]
    if exp == "perturbation" and sheet:
        md += ["", f"![perturbation sheet]({sheet['file']})", "",
               perturb_sheet.physics_line(sheet["check"]) + "."]
    vids = [v for v in videos if v["experiment"] == exp]
    if vids:
        md += ["", "Videos (wrist view beside a third-person view): " + "; ".join(
            f"[{v['outcome']}: {v['label']}, seed {v['seed']}]({v['file']})"
            + ("" if v["reproduced"] else " (the replay differs from the evaluation)")
            for v in vids) + "."]
    return md


def write_report(runner, plan, interp, videos, sheet):
    """experiments.md, experiments.json and one figure per experiment, from what is on
    disk now. Returns the JSON document."""
    os.makedirs(runner.out, exist_ok=True)
    a = runner.args
    doc = {"generated_utc": datetime.datetime.now(datetime.timezone.utc).strftime(
               "%Y-%m-%dT%H:%M:%SZ"),
           "data": runner.data, "task": runner.task, "runs": runner.runs,
           "seeds": [runner.seeds[0], runner.seeds[-1]], "episodes": len(runner.seeds),
           "timeout_s": a.timeout, "n_infer": a.n_infer, "preset": a.preset, "steps": a.steps,
           "demonstrations": len(runner.meta.get("episode_files", [])),
           "experiments": {}, "interpretability": interp, "videos": videos,
           "perturbation_sheet": sheet}
    md = ["# Experiments of paper Sec. VII-B on `%s`" % runner.task, "",
          f"Generated {doc['generated_utc']} by `tools/experiments.py` from the files under "
          f"`{runner.runs}`. Demonstrations: `{runner.data}` ({doc['demonstrations']} episodes); "
          f"held-out seeds {runner.seeds[0]}-{runner.seeds[-1]} ({len(runner.seeds)}), the same "
          f"for every condition; timeout {a.timeout if a.timeout is not None else 'default'} s, "
          f"N_infer {a.n_infer if a.n_infer is not None else 'checkpoint default'}.", "",
          "Rates: successes / episodes with the 95% Wilson interval. McNemar: exact two-sided "
          "test on the seeds both conditions ran; b = seeds where the first succeeded and the "
          "second failed, c = the reverse; p-values are not corrected for the number of pairs "
          "(the Bonferroni threshold of each experiment is given). The paper's numbers are "
          "from its own setting (Sec. VII-B), not this simulator.", ""]
    titles = {"fusion": "1. Fusion comparison", "ablation": "2. Modality ablation",
              "perturbation": "3. Visual perturbation (no retraining)"}
    for exp, conds in plan.items():
        table, named = experiment_table(runner, exp, conds)
        fig = f"{exp}.png"
        if named:
            runs, styles = figure_order(exp, conds, named)
            report.plot_eval(runs, os.path.join(runner.out, fig), title=titles[exp], styles=styles)
        table["figure"] = fig if named else None
        doc["experiments"][exp] = table
        md += experiment_markdown(titles[exp], exp, conds, table, fig if named else None,
                                  sheet, videos)
        md.append("")
    md += ["## 4. Interpretability: modal influence ratios by phase", ""]
    if interp and interp.get("phases"):
        plot_phase_shares(interp["phases"], interp["per_episode"],
                          os.path.join(runner.out, "interpretability.png"),
                          title=f"{runner.task}: SO-TA modal shares by phase, "
                                f"{interp['n_episodes']} validation episodes", task=runner.task)
        md += interpretability_markdown(interp) + ["", "![interpretability](interpretability.png)"]
        maps = phase_maps(interp["per_episode"], os.path.join(runner.out, "explain"))
        if maps:
            plot_phase_maps(maps, os.path.join(runner.out, "heatmaps.png"),
                            title=f"{runner.task}: where the OT weights go, per phase, averaged "
                                  f"over {interp['n_episodes']} validation episodes")
            md += ["", "Per phase, the mean wrist frame and the mean eq. (heatmap) over it, "
                   "averaged over the same episodes (each phase on its own colour scale: under "
                   "the panel its mid value and how far the cells depart from it; a "
                   "uniform zeta would be 1/N_patch everywhere):", "",
                   "![heatmaps](heatmaps.png)"]
    else:
        md.append("not run")
    md.append("")
    _write_json(os.path.join(runner.out, "experiments.json"), doc)
    atomic_write(os.path.join(runner.out, "experiments.md"), "\n".join(md))
    return doc


def print_summary(doc):
    """The rates next to the paper's, and the significant pairs, on stdout."""
    for exp, table in doc["experiments"].items():
        print(f"\n{exp}:")
        for r in table["conditions"]:
            paper = "-" if r["paper_pct"] is None else f"{r['paper_pct']:g}%"
            if r.get("missing"):
                print(f"  {r['label']:30s} not run{'':26s} paper {paper}")
                continue
            print(f"  {r['label']:30s} {r['k']:4d}/{r['n']:<4d} {_pct(r['rate']):>6s} "
                  f"(Wilson {_pct(r['ci_low'])}-{_pct(r['ci_high'])})  paper {paper}")
        sig = [p for p in table["pairs"] if p["p"] < ALPHA]
        print(f"  McNemar: {len(sig)} of {len(table['pairs'])} pairs with p < {ALPHA:g}" +
              "".join(f"\n    {p['a']} vs {p['vs']}: b {p['b']}, c {p['c']}, "
                      f"p = {stats.fmt_p(p['p'])}" for p in sig))
    interp = doc.get("interpretability")
    if interp and interp.get("phases"):
        print(f"\ninterpretability ({interp['n_episodes']} validation episodes), vision share "
              f"mean (sd over episodes), paper:")
        paper = _stage("05_explain").paper_pct(doc.get("task"))
        for name, row in interp["phases"].items():
            v = row["vision"]
            sd = "-" if v["sd"] is None else f"{100 * v['sd']:.1f}"
            pv = paper.get(name, {}).get("vision")
            print(f"  {name:10s} {100 * v['mean']:5.1f}% ({sd})  paper "
                  f"{'-' if pv is None else f'{pv:g}%'}")


# ---------------------------------------------------------------------------------------
# The whole command
# ---------------------------------------------------------------------------------------
def run(args):
    only = tuple(args.only.split(",")) if args.only else EXPERIMENTS
    bad = [x for x in only if x not in EXPERIMENTS]
    if bad:
        raise ExperimentError(f"--only {bad[0]!r}: choose from {', '.join(EXPERIMENTS)}")
    for flag, v, lo in (("--episodes", args.episodes, 1), ("--workers", args.workers, 1),
                        ("--explain-episodes", args.explain_episodes, 0)):
        if v < lo:
            raise ExperimentError(f"{flag} {v}: must be >= {lo}")
    runner = Runner(args)
    plan = build_plan(runner.task)
    saved = {name: os.path.join(runner.out, name + ".json")
             for name in ("videos", "interpretability", "perturbation_sheet")}
    videos, interp, sheet = (_read_json(p) if os.path.exists(p) else None for p in saved.values())
    videos = videos or []
    print(f"=== experiments on {runner.task}: {runner.data}, seeds {runner.seeds[0]}-"
          f"{runner.seeds[-1]}, runs in {runner.runs}, report in {runner.out}"
          f"{' (dry run: nothing is run)' if args.dry_run else ''}", flush=True)
    import torch
    torch.set_num_threads(1)                 # explain and video replays: one thread, as
    policy_cache = {}                        # each evaluation worker uses
    if not args.report_only:
        for t in trainings_needed(plan, only):
            runner.train(t)
        seen = {}
        for exp in (e for e in only if e in plan):
            for c in plan[exp]:
                runner.evaluate(exp, c, seen)
            if args.dry_run:
                continue
            os.makedirs(runner.out, exist_ok=True)
            if args.videos:
                record_videos(runner, exp, plan[exp], videos, policy_cache)
                _write_json(saved["videos"], videos)
            if exp == "perturbation":
                sheet = make_sheet(runner, sheet, saved["perturbation_sheet"])
            write_report(runner, plan, interp, videos, sheet)   # a partial report, early
        if "explain" in only:
            interp = run_explain(runner, args) or interp
            if interp is not None:
                _write_json(saved["interpretability"], interp)
    if args.dry_run:
        return None
    doc = write_report(runner, plan, interp, videos, sheet)
    print_summary(doc)
    print(f"\nwrote {os.path.join(runner.out, 'experiments.md')}, experiments.json, figures "
          f"({', '.join(f for f in sorted(os.listdir(runner.out)) if f.endswith('.png'))})"
          f"{', videos/' if videos else ''}")
    return doc


def make_sheet(runner, sheet, path):
    """The perturbation contact sheet and physics check (tools/perturb_sheet.py) on the
    first held-out seeds, unless already on disk. -> its record for the report."""
    if sheet is not None and os.path.exists(os.path.join(runner.out, sheet["file"])):
        return sheet
    seeds = runner.seeds[:SHEET_SEEDS]
    chk = perturb_sheet.perturbation_sheet(os.path.join(runner.out, "perturbation_sheet.png"),
                                           seeds, runner.task)
    sheet = {"file": "perturbation_sheet.png", "seeds": seeds, "check": chk}
    _write_json(path, sheet)
    print(f"[sheet] {os.path.join(runner.out, sheet['file'])}; {perturb_sheet.physics_line(chk)}")
    return sheet


def run_explain(runner, args):
    eps = validation_episodes(runner.meta, runner.data)
    ckpt = os.path.join(runner.run_dir(SOTA), "ckpt.pt")
    if not eps:
        print("[explain] the dataset has no validation episodes (02_preprocess --val-frac 0): "
              "skipped")
        return None
    take = eps[:args.explain_episodes]
    note = "" if len(take) >= args.explain_episodes else \
        f" (only {len(eps)} validation episodes exist; asked for {args.explain_episodes})"
    print(f"[explain] {len(take)} validation episodes with {ckpt}{note}", flush=True)
    if args.dry_run or not take:
        return None
    per = explain_episodes(ckpt, take, os.path.join(runner.out, "explain"),
                           progress=not args.quiet, task=runner.task)
    return {"ckpt": ckpt, "ckpt_step": per[0]["ckpt_step"], "asked": args.explain_episodes,
            "task": runner.task,
            "n_episodes": len(per), "phases": aggregate_phases(per), "per_episode": per}


def _write_json(path, obj):
    atomic_write_json(path, obj, sort_keys=True)


def _env(name, default, cast=str):
    """A knob's default from reproduce.sh's environment variable (empty = unset)."""
    v = os.environ.get(name, "")
    return cast(v) if v != "" else default


def build_parser():
    ap = argparse.ArgumentParser(
        allow_abbrev=False,
        description="Train and evaluate the fusion comparison, modality ablation, visual "
                    "perturbation and interpretability experiments (paper Sec. VII-B) on the "
                    "same demonstrations and held-out seeds; resumable; writes a report.")
    data = os.path.join(_env("DATA", "data/peg"), "dataset.npz")
    ap.add_argument("--data", default=data, help="02_preprocess dataset (default $DATA/dataset.npz)")
    ap.add_argument("--runs", default=_env("RUNS", "runs"), help="run folders (default $RUNS or runs)")
    ap.add_argument("--report-dir", default=None, help="report folder (default RUNS/experiments)")
    ap.add_argument("--episodes", type=int, default=_env("EVAL_EPISODES", 200, int),
                    help="held-out rollouts per condition (default $EVAL_EPISODES or 200)")
    ap.add_argument("--seed", type=int, default=_env("EVAL_SEED", 1000, int),
                    help="first held-out seed (default $EVAL_SEED or 1000)")
    ap.add_argument("--workers", type=int, default=_env("WORKERS", 2, int),
                    help="evaluation worker processes (default $WORKERS or 2)")
    ap.add_argument("--steps", type=int, default=_env("STEPS", None, int),
                    help="training steps (default $STEPS, else the preset's)")
    ap.add_argument("--preset", default=_env("PRESET", "quick"), help="03_train preset")
    ap.add_argument("--batch-size", type=int, default=None, help="03_train --batch-size")
    ap.add_argument("--model-json", default=None, help="03_train --model-json (sota.Config fields)")
    ap.add_argument("--init-encoder", metavar="FILE", default=None,
                    help="03_train --init-encoder, for every training (the task's recipe)")
    ap.add_argument("--freeze-encoder", action="store_true",
                    help="03_train --freeze-encoder, for every training")
    ap.add_argument("--feature-cache", type=int, default=None, metavar="K",
                    help="03_train --feature-cache, for every training")
    ap.add_argument("--start-weight", type=float, default=None,
                    help="03_train --start-weight, for every training")
    ap.add_argument("--train-threads", type=int, default=_env("TRAIN_THREADS", None, int),
                    help="03_train --threads (default $TRAIN_THREADS, else 03_train's)")
    ap.add_argument("--timeout", type=float, default=_env("TIMEOUT", None, float),
                    help="episode timeout in s (default $TIMEOUT, else 04_rollout's 100 s); a "
                         "non-default value gets its own evaluation folders")
    ap.add_argument("--n-infer", type=int, default=_env("N_INFER", None, int),
                    help="DDIM steps per decision (default $N_INFER, else the checkpoint's); "
                         "a non-default value gets its own evaluation folders")
    ap.add_argument("--n-sim", type=int, default=None,
                    help="04_rollout --n-sim (bootstrap episodes of the cutoff selection)")
    ap.add_argument("--explain-episodes", type=int,
                    default=_env("EXPLAIN_EPISODES", EXPLAIN_EPISODES, int),
                    help=f"validation episodes explained (default $EXPLAIN_EPISODES or "
                         f"{EXPLAIN_EPISODES})")
    ap.add_argument("--no-videos", dest="videos", action="store_false",
                    default=_env("VIDEOS", "1") != "0",
                    help="no success / failure videos (also VIDEOS=0)")
    ap.add_argument("--only", default=None,
                    help=f"comma list of experiments to run: {','.join(EXPERIMENTS)} (the "
                         f"report always covers all that are on disk)")
    ap.add_argument("--report-only", action="store_true",
                    help="train and evaluate nothing: rebuild the report from disk")
    ap.add_argument("--dry-run", action="store_true",
                    help="print what would be trained and evaluated, run nothing")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    return ap


def main(argv=None):
    return run_command(build_parser, run, ExperimentError, argv)


if __name__ == "__main__":
    sys.exit(main())
