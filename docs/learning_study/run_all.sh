#!/usr/bin/env bash
# The issue-9 study, in steps sharing one outdir (a later step resumes the earlier runs).
set -x
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
PY=.venv/bin/python
OUT=runs/learning_study
$PY examples/learning_study.py --tasks I --methods dcg,dcg-no-shaping,vdn-graph,dcg-reference,anchor-vdn --episodes 200 --jobs 2 --outdir $OUT --report step1_task_I_200
$PY examples/learning_study.py --tasks 1x1,2x2,V --methods dcg,vdn-graph,anchor-vdn --episodes 200 --jobs 2 --outdir $OUT --report step2_1x1_2x2_V_200
$PY examples/learning_study.py --tasks I --methods dcg,anchor-vdn --episodes 1000 --jobs 2 --outdir $OUT --report step3_task_I_1000
# Session 2: from one robot to a team (1x2, 2x1), the IQL anchor, the GRU-128 lead, a 2x2 plateau check.
$PY examples/learning_study.py --tasks 1x1,1x2,2x1,2x2,I,V --methods dcg,vdn-graph,anchor-vdn,anchor-iql --episodes 200 --jobs 2 --outdir $OUT --report step4_small_cases_iql_200
$PY examples/learning_study.py --tasks 2x2,I,V --methods dcg,dcg-gru128,anchor-vdn,vdn-graph --episodes 200 --jobs 2 --outdir $OUT --report step5_gru128_200
# Checkpoints written before episodes_per_poll was recorded are not resumed: a fresh outdir for 1000 episodes.
$PY examples/learning_study.py --tasks 2x2 --methods dcg --seeds 0 --episodes 1000 --jobs 2 --outdir runs/learning_study_2x2_1000 --report step6_2x2_seed0_1000
# Session 3 (a fresh machine: the earlier runs were gone): task V to 1000 episodes with the defaults.
$PY examples/learning_study.py --tasks V --methods dcg,anchor-vdn --episodes 1000 --jobs 2 --outdir $OUT --report step7_V_1000
# The baselines of c3f.algorithms on 2x2 (UPDeT at its reference width 32: see docs/algorithms.md).
$PY examples/learning_study.py --tasks 2x2 --methods iql,vdn,qmix,qtran --episodes 200 --jobs 2 --outdir runs/learning_study_baselines --report baselines_2x2_200
$PY examples/learning_study.py --tasks 2x2 --methods updet --hidden-size 32 --episodes 200 --jobs 2 --outdir runs/learning_study_updet32 --report updet32_2x2_200
# GRU 128 to 1000 episodes on I and V (seeds 0-1: CPU time).
$PY examples/learning_study.py --tasks I,V --methods dcg-gru128 --seeds 0,1 --episodes 1000 --jobs 2 --outdir $OUT --report step8_gru128_1000
