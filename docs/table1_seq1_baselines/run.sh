#!/usr/bin/env bash
# Table I, sequence 1, paper scale: QMIX- and QTRAN-transfer, seed 0 only (what the CPU allowed in
# the stop that added them; C3F and DCG-transfer over seeds 0-9 are in docs/table1_seq1/).
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
.venv/bin/python examples/c3f_navigation.py --paper --methods QMIX-transfer,QTRAN-transfer --seeds 0 --outdir runs/table1_seq1_baselines
