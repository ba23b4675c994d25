#!/usr/bin/env bash
# Table I at paper budgets on sequences 2-4, seed 0 (what the shared 2-core CPU allowed in one stop).
# Sequence 1: docs/table1_seq1 (C3F, DCG-transfer, seeds 0-9) and docs/table1_seq1_baselines (QMIX-,
# QTRAN-transfer, seeds 0-2).
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
M=C3F,DCG-transfer,QMIX-transfer,QTRAN-transfer
.venv/bin/python examples/c3f_navigation.py --paper --sequences 2,3 --methods $M --seeds 0 --jobs 2 --outdir runs/table1_paper
.venv/bin/python examples/c3f_navigation.py --paper --sequences 4 --methods $M --seeds 0 --outdir runs/table1_paper
