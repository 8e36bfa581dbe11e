"""What the chapters share and what they run beside them, each with one home (README,
"Files").

Plumbing that several chapters would otherwise copy:
    lib.layout      the feature layout (T_w, T_h, the force / pose / action columns):
                    02_preprocess computes it, sota.Config takes its widths from it
    lib.files       atomic writes of text, JSON, npz, torch and figure files; the checks
                    of an --out folder and of a file's format; the fingerprint hash
    lib.rotations   quaternions (x, y, z, w), rotation matrices and the 6D rotation,
                    element by element (bit-identical for one row or a whole episode)
    lib.episode_files  the episode file: its arrays, the atomic writer and the one
                    reader (01_collect writes it, every later stage reads it)
    lib.collection  01_collect's run over many episodes: worker processes, progress,
                    retries, resume, summary.json
    lib.collect_cli 01_collect's flags and their checks
    lib.dataset_files  02_preprocess's files: the episodes it reads and checks, the
                    dataset and frames files, their fingerprints, load_dataset
    lib.checkpoint  the checkpoint schema and `load_policy`: what 03_train writes and
                    04_rollout / 05_explain read, without importing the trainer
    lib.run_files   03_train's run: its state, the dataset checks, RUN/ckpt.pt and
                    meta.json, --resume, metrics.jsonl, --init-encoder
    lib.distributed 03_train's device, torchrun ranks, threads and DDP
    lib.precision   the autocast dtype the hardware runs fast (training, pretraining)
    lib.train_cli   03_train's flags and the configs they make
    lib.batches     03_train's batches: distinct frames, gathers, shifts, token cache
    lib.eval_files  04_rollout's files: the checkpoint it evaluates, results.jsonl and
                    eval_config.json (resume), a folder's summary, cutoff and figures
    lib.eval_workers  04_rollout's worker processes and their watchdog
    lib.eval_cli    04_rollout's flags and the evaluation settings they make
    lib.frame_cache 04_rollout's frame cache: each camera frame encoded once
    import_stage    (here) import a chapter whose file name starts with a digit
    run_command     (here) the main() of a command: one-line errors, exit status 2
    brief           (here) an exception as a short line for such an error

Parts of a stage that a reader of the method can skip:
    lib.report      the figures and tables the stages write (contact sheet, loss curves,
                    eval / cutoff plots, latency.md, explain figures, phases.md)
    lib.video       rollout videos (04 --video) and the explain overlay (05), VP9 WebM
    lib.latency     04_rollout --latency: Table III, one decision's time against N_infer
    lib.timing      the parts of one decision, under 04_rollout --latency's Table III
    lib.recovery    01_collect's recovery kicks (DART, --recovery-noise-mm; not in the paper)
    lib.camera      the wrist camera's projection in numpy (benchmarks, probe labels,
                    diagnostics)
    lib.vision_probe  the encoder pretraining of the peg and connector recipes
                    (reproduce.sh's pretrain_encoder stage) and the vision probe
    lib.task_report   a task's policy beside its expert (reproduce.sh's task_report stage)

The chapters keep the method; this package keeps what they would otherwise copy or carry.
"""
import importlib
import re
import sys


def import_stage(name):
    """The chapter module `name` ("01_collect", ..., "sota"). A file name that starts
    with a digit cannot be imported with an import statement; importlib caches the
    module, so every caller shares one copy. Importing a chapter only defines things."""
    return importlib.import_module(name)


def brief(e, limit=120):
    """An exception as one short line for an error message: "Type: the first sentence of
    its first line". A longer sentence is cut at a word boundary, within `limit`
    characters, and marked with "...", never mid-word (torch's messages run on for several
    sentences of advice)."""
    text = next((" ".join(line.split()) for line in str(e).splitlines() if line.strip()), "")
    first = re.split(r"(?<=[.!?])\s", text, maxsplit=1)[0].rstrip(".")
    if len(first) > limit:
        first = first[:limit].rsplit(" ", 1)[0].rstrip(",;:") + "..."
    return f"{type(e).__name__}: {first}" if first else type(e).__name__


def run_command(build_parser, run, errors, argv=None):
    """main() of a command line: parse argv with build_parser(), then run(args). An
    expected error (an instance of `errors`, the command's bad-input exception) is
    printed as one line "error: ..." on stderr and gives exit status 2; returns 0
    otherwise. Unknown flags are argparse's error (exit status 2, usage printed)."""
    args = build_parser().parse_args(argv)
    try:
        run(args)
    except errors as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
