#!/usr/bin/env bash
# Table I, sequence 1, paper scale, seeds in pairs: each invocation resumes the finished seeds and
# rewrites the table for all seeds so far.
# Written before the recipe took --sequences / --methods: it now adds a sequence column and names the
# figures learning_curve_seq1.png and trajectories_seq1.png; the command below still runs the same arms.
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
seeds=""
for pair in "0,1" "2,3" "4,5" "6,7" "8,9"; do
  seeds="${seeds:+$seeds,}$pair"
  date
  .venv/bin/python examples/c3f_navigation.py --paper --seeds "$seeds" --jobs 2 --outdir runs/table1_seq1
done
date
