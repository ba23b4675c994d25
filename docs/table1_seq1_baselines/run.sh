#!/usr/bin/env bash
# Table I, sequence 1, paper scale: QMIX- and QTRAN-transfer, seeds 0-2 (seed 0 from the stop that
# added them, seeds 1-2 from the next; C3F and DCG-transfer over seeds 0-9 are in docs/table1_seq1/).
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
.venv/bin/python examples/c3f_navigation.py --paper --methods QMIX-transfer,QTRAN-transfer --seeds 0,1,2 --outdir runs/table1_seq1_baselines
