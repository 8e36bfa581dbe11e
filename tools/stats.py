"""Paired comparison of evaluations on the same seeds: rates with their Wilson interval
and the exact McNemar test for every pair.

Seed s gives the same initial scene to every checkpoint and every evaluation condition
(01_collect), so two evaluations over the same held-out seeds are paired: per seed, both
succeeded, both failed, or exactly one did. Only the discordant seeds carry information
about which condition is better:

    b = seeds where A succeeded and B failed,   c = seeds where B succeeded and A failed.

Under the null hypothesis "A and B succeed equally often" each discordant seed is a fair
coin, b ~ Binomial(b + c, 1/2), and the exact two-sided p-value is

    p = min(1, 2 P(X <= min(b, c))),   X ~ Binomial(b + c, 1/2)     (p = 1 when b + c = 0).

Rates use 04_rollout.wilson_interval (its one home: the 95% Wilson score interval).

Run:
    .venv/bin/python tools/stats.py runs/peg_sota/eval runs/peg_ca/eval runs/peg_concat/eval
prints one line per folder (successes / episodes, rate, Wilson 95%) and one line per
pair (seeds paired, b, c, exact McNemar p); --json PATH also writes both tables. Instant.
"""
import argparse
import itertools
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from lib import import_stage                                   # noqa: E402
from lib.files import atomic_write_json                        # noqa: E402


def _rollout():
    return import_stage("04_rollout")


def _by_seed(records, name):
    """{seed: success (bool)}; a seed listed twice is an error (results.jsonl has one
    line per seed)."""
    out = {}
    for r in records:
        s = int(r["seed"])
        if s in out:
            raise ValueError(f"{name}: seed {s} appears twice")
        out[s] = bool(r["success"])
    return out


def mcnemar_p(b, c):
    """Exact two-sided McNemar p-value for b and c discordant pairs (integer arithmetic
    up to the last division, so it is exact for any b + c)."""
    b, c = int(b), int(c)
    if b < 0 or c < 0:
        raise ValueError(f"discordant counts must be >= 0, got b={b}, c={c}")
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(b, c) + 1))   # 2^n P(X <= min(b, c))
    return min(1.0, 2 * tail / 2 ** n)


def mcnemar(records_a, records_b):
    """Pair two lists of per-seed records (dicts with "seed" and "success") by seed and
    test them. Seeds present in only one list are left out (counted in n_unpaired).
    -> dict(b, c, n_paired, n_both_success, n_both_failure, n_unpaired, p)."""
    a, bb = _by_seed(records_a, "A"), _by_seed(records_b, "B")
    seeds = sorted(set(a) & set(bb))
    b = sum(1 for s in seeds if a[s] and not bb[s])
    c = sum(1 for s in seeds if bb[s] and not a[s])
    both = sum(1 for s in seeds if a[s] and bb[s])
    return {"b": b, "c": c, "n_paired": len(seeds), "n_both_success": both,
            "n_both_failure": len(seeds) - b - c - both,
            "n_unpaired": len(set(a) ^ set(bb)), "p": mcnemar_p(b, c)}


def rate(records):
    """Successes, episodes, rate and the 95% Wilson interval (04_rollout)."""
    n = len(records)
    k = sum(1 for r in records if r["success"])
    lo, hi = _rollout().wilson_interval(k, n)
    return {"k": k, "n": n, "rate": k / n if n else None, "ci_low": lo, "ci_high": hi}


def pairwise(named_records):
    """McNemar for every pair, in the given order: [(label_a, label_b, mcnemar dict)].
    named_records: list of (label, records)."""
    return [(la, lb, mcnemar(ra, rb))
            for (la, ra), (lb, rb) in itertools.combinations(named_records, 2)]


def load_dirs(dirs):
    """[(label, records)] from evaluation folders (results.jsonl, 04_rollout format);
    the label is the folder's last two path parts, as 04_rollout --compare names them."""
    ro = _rollout()
    out = []
    for d in dirs:
        path = os.path.join(d, "results.jsonl")
        if not os.path.exists(path):
            raise ValueError(f"{path}: not found")
        out.append(("/".join(os.path.normpath(d).split(os.sep)[-2:]), ro.read_results(path)))
    return out


def fmt_p(p):
    """p-values as a reader compares them with 0.05: 3 significant digits, small ones
    in scientific notation."""
    return f"{p:.3g}" if p >= 1e-3 else f"{p:.2e}"


def rate_lines(named_records):
    w = max([len(lab) for lab, _ in named_records] + [10])
    lines = []
    for lab, rec in named_records:
        r = rate(rec)
        pct = "-" if r["rate"] is None else f"{100 * r['rate']:.1f}%"
        lines.append(f"{lab:{w}s}  {r['k']:4d}/{r['n']:<4d} {pct:>6s}  "
                     f"(Wilson 95% {100 * r['ci_low']:.1f}-{100 * r['ci_high']:.1f}%)")
    return lines


def pair_lines(rows):
    w = max([len(a) + len(b) + 4 for a, b, _ in rows] + [10])
    return [f"{a + ' vs ' + b:{w}s}  paired {m['n_paired']:4d}  b {m['b']:3d}  c {m['c']:3d}  "
            f"McNemar exact p = {fmt_p(m['p'])}" for a, b, m in rows]


def main(argv=None):
    ap = argparse.ArgumentParser(
        allow_abbrev=False,
        description="Success rates (Wilson 95%) and pairwise exact McNemar tests of "
                    "evaluation folders run on the same seeds.")
    ap.add_argument("dirs", nargs="+", metavar="DIR",
                    help="evaluation folders written by 04_rollout (results.jsonl)")
    ap.add_argument("--json", help="also write the rates and the pairs to this JSON file")
    args = ap.parse_args(argv)
    try:
        named = load_dirs(args.dirs)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows = pairwise(named)
    print("\n".join(rate_lines(named)))
    if rows:
        print("b = first succeeded, second failed; c = the reverse; on the seeds both ran")
        print("\n".join(pair_lines(rows)))
    if args.json:
        doc = {"rates": {lab: rate(rec) for lab, rec in named},
               "pairs": [{"label_a": a, "label_b": b, **m} for a, b, m in rows]}
        atomic_write_json(args.json, doc, sort_keys=True)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
