"""`make bench-queries`: does DUO's query selection buy a better policy per label (issue 16)?

The fair profile (the `cpu` preset with the budget, spacing and length below; docs/benchmarks/queries.md
says why): every preference run spends its whole budget B = 100 before it ends, DUO included. DUO's
elbow keeps 4-8 of the 20 pairs a session offers (measured on the earlier budget-400 profile:
4.7-7.3 a session after the first), so with a session every 2000 steps from step 5000 the
slowest DUO seed measured there would spend 100 by about 37k of the 60k steps.

Parts, run in this order (each a list of `rlhf train --preset cpu` runs, seeds 0-4):

  walker      duo, entropy, disagreement, uniform, qpa and sac (true reward) on walker_walk
  cheetah     the same six on cheetah_run
  spread      the baselines asked at DUO's spread over time (the paper's section 5.2, Fig. 2d):
              queries per session = B / the sessions DUO needed to spend B (the mean over the
              five duo runs of the task), so that "DUO queries for longer" is not the only
              difference; for each task once its duo runs are finished. Before the variants:
              it is the run that tells DUO's selection from DUO's timing
  variants    duo's open numerics on walker_walk: duo-sign, duo-pretanh, duo-kq, duo-ev90
  control     duo again on a later host, where the runs it is set beside ran (a seed's runs are
              the same only on one host: this tells a scheme's gap from the host's): walker_walk
              seeds 1-2 beside the variants, seeds 3-4 beside the spread runs; cheetah_run seeds
              0-4 beside the spread runs and the best variant. The spread part runs a seed's
              rerun just before that seed's spread runs, so the two share a host
  best        the variant with the highest mean final return on walker_walk, on cheetah_run, so
              that each task has a row for DUO's best variant; once all the variants' runs are in
  methods     the paper's other baselines and their compositions with DUO (issue 37), with SAC's
              numerics pinned (float32 by --no-bf16, torch's AVX2 kernels by ATEN_CPU_CAPABILITY=avx2)
              so that a seed is the same run on every host:
              per task (walker_walk, cheetah_run) and seed, duo and qpa at DUO's pace again in
              float32 (the comparators), then surf, rune, mrn (each with disagreement selection,
              as their code runs them), duo+surf and duo+rune; duo+mrn once MRN's five seeds beat
              PEBBLE's three schemes' means on the task; qpa+X at DUO's pace for each X whose
              composition lifted DUO's mean (so that QPA gets what helped DUO)
  headline    seeds 5-9 on walker_walk of the best composition, duo and qpa at DUO's pace (float32),
              once the compositions' five seeds are in: they join the methods part's cells
  gym         duo and qpa against SAC on Gymnasium's Hopper-v5 (issue 41), float32, five seeds: whether
              the answer for dm_control carries over to a task whose episodes end when the robot falls
  quadruped   the six of `walker` on quadruped_walk (the paper's strongest DUO result)
  drawer      the six on Meta-World's drawer-open, scored by success rate

A finished run's evaluation curve is kept in the repository
(benchmarks/results/queries/runs/<env>/<run>.csv) and never run again; an interrupted run
continues from its checkpoint under --runs-dir. `--max-runs` stops after that many new runs.
Every call aggregates whatever is finished: summary.csv (mean and IQM of the final return with
95% stratified-bootstrap confidence intervals, and DUO's probability of improvement over each
baseline with its interval, computed as rliable does for one task), plots with intervals, the mechanism's
curves (the reward's accuracy on fresh on-policy pairs, and its rank correlation with the true
reward, against queries asked), whether a run's on-policy accuracy predicts its final return
(mechanism.csv and mechanism-<env>.png: Spearman's rho over every preference run of a task),
the spread runs against the same schemes at 20 a session (spread.csv), each DUO variant's
decision by the rule in `variant_decisions` (variants.csv), the schemes over all tasks
at once as fractions of SAC's return (across.csv), DUO against each baseline seed by seed
(paired.csv: the seeds share their first 5000 steps), and the Markdown
tables for docs/benchmarks/queries.md and methods.md (`--readme`).

Runs go `--jobs` at a time with one torch thread each. The final return is the last evaluation
(5 deterministic episodes at 60k steps). Results of the earlier budget-400 profile (three seeds,
75 runs) are kept in benchmarks/results/queries-b400/.
"""

from __future__ import annotations

import argparse
from pathlib import Path

# the runner, statistics, plots and report live in benchmarks/queries/ (this folder is on the path
# when the script runs, and where a test or another benchmark imports it)
from queries import paths, report, runner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--parts", default=",".join(runner.PARTS), help="comma-separated, from: " + ", ".join(runner.PARTS)
    )
    parser.add_argument("--seeds", default=",".join(map(str, runner.SEEDS)))
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--max-runs", type=int, default=None, help="stop after this many new runs")
    parser.add_argument("--runs-dir", type=Path, default=paths.ROOT / "runs" / "bench-queries")
    parser.add_argument("--aggregate-only", action="store_true")
    parser.add_argument("--list", action="store_true", help="print the plan with what is finished, and stop")
    parser.add_argument(
        "--readme", action="store_true", help="also write the tables into docs/benchmarks/queries.md and methods.md"
    )
    parser.add_argument(
        "--saturation",
        action="store_true",
        help="count, in each run checkpoint under --runs-dir, the steps whose stored action is "
        "too near the tanh's bounds for atanh to recover its sample (duo against "
        "duo-pretanh), and stop",
    )
    args = parser.parse_args()
    if args.saturation:
        print(runner.saturation_lines(args.runs_dir))
        return
    parts, seeds = args.parts.split(","), [int(s) for s in args.seeds.split(",")]
    runner.plan(parts, seeds)  # an unknown part stops here, whatever was asked
    if args.list:
        runner.list_plan(parts, seeds, args.runs_dir, args.jobs)
        return
    if not args.aggregate_only:
        runner.run_all(parts, seeds, args.jobs, args.max_runs, args.runs_dir)
    report.report(readme=args.readme)


if __name__ == "__main__":
    main()
