#!/usr/bin/env bash
# The issue-9 study, in three steps sharing one outdir (a later step resumes the earlier runs).
set -x
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
PY=.venv/bin/python
OUT=runs/learning_study
$PY examples/learning_study.py --tasks I --methods dcg,dcg-no-shaping,vdn-graph,dcg-reference,anchor-vdn --episodes 200 --jobs 2 --outdir $OUT --report step1_task_I_200
$PY examples/learning_study.py --tasks 1x1,2x2,V --methods dcg,vdn-graph,anchor-vdn --episodes 200 --jobs 2 --outdir $OUT --report step2_1x1_2x2_V_200
$PY examples/learning_study.py --tasks I --methods dcg,anchor-vdn --episodes 1000 --jobs 2 --outdir $OUT --report step3_task_I_1000
