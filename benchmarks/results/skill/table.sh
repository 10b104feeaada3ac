#!/usr/bin/env bash
# Regenerates benchmarks/results/skill.md from the eval reports in this folder (run from the repo root).
# Every row: pick-place unless named, 10 expert demos (demo seed 0), training seed 0 unless named,
# 3000 x 64, lr 5e-4, 256 points, one thread, the small network.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
exec ../../../.venv/bin/python ../../eval_table.py \
  "straight-line experts: history own, diagnostic=base_s0_dev99.json" \
  "straight-line experts: history own, n_action_steps 1, diagnostic=base_s0_a1_dev99.json" \
  "straight-line experts: history current, diagnostic=hcur_s0_dev99.json" \
  "straight-line experts: history own, n_action_steps 3=base_s0_a3_s7.json" \
  "straight-line experts: history own, n_action_steps 1=base_s0_a1_s7.json" \
  "straight-line experts: history own=base_s0_s11.json" \
  "straight-line experts: history current=hcur_s0_s11.json" \
  "straight-line experts: history own=base_s0_s11_k6.json" \
  "straight-line experts: history current=hcur_s0_s11_k6.json" \
  "current experts: sgd (DDIM head), diagnostic=sgd_s0_dev99.json" \
  "current experts: sgd-flow (one-step head), diagnostic=flow_s0_dev99.json" \
  "current experts: sgd (DDIM head), diagnostic=sgd_s0_dev99_k6.json" \
  "current experts: sgd-flow (one-step head), diagnostic=flow_s0_dev99_k6.json" \
  "current experts: sgd (DDIM head)=sgd_s0_s11.json" \
  "current experts: sgd (DDIM head)=sgd_s0_s11_k6.json" \
  "current experts: sgd (DDIM head)=sgd_s0_s0.json" \
  "current experts: sgd-flow (one-step head)=flow_s0_s0.json" \
  "current experts: sgd (DDIM head)=sgd_s0_s0_k6.json" \
  "current experts: sgd-flow (one-step head)=flow_s0_s0_k6.json" \
  "current experts: push, training seed 0, diagnostic=push_s0_dev99.json" \
  "current experts: push, training seed 1 on training seed 0's scenes=push_s1_on_s0.json" \
  "current experts: shelf-place at k 6=shelf_s0_s0_k6.json" \
  "6000 training steps: push on fresh scenes (evaluation seed 30 + training seed)=push6k_s0_fresh30.json" \
  "6000 training steps: push on fresh scenes (evaluation seed 30 + training seed)=push6k_s1_fresh31.json" \
  "6000 training steps: push on fresh scenes (evaluation seed 30 + training seed)=push6k_s2_fresh32.json" \
  "6000 training steps: shelf-place at k 6=shelf6k_s0_s0_k6.json" \
  "6000 steps, n_action_steps 3 (the old default), diagnostic=push6k_s0_dev99_k6_a3.json" \
  "6000 steps, n_action_steps 3 (the old default), diagnostic=push6k_s1_dev99_k6_a3.json" \
  "6000 steps, n_action_steps 3 (the old default), diagnostic=push6k_s2_dev99_k6_a3.json" \
  "6000 steps, n_action_steps 2, diagnostic=push6k_s0_dev99_k6_a2.json" \
  "6000 steps, n_action_steps 2, diagnostic=push6k_s2_dev99_k6_a2.json" \
  "6000 steps, n_action_steps 1 (the new default), diagnostic=push6k_s0_dev99_k6_a1.json" \
  "6000 steps, n_action_steps 1 (the new default), diagnostic=push6k_s1_dev99_k6_a1.json" \
  "6000 steps, n_action_steps 1 (the new default), diagnostic=push6k_s2_dev99_k6_a1.json" \
  "6000 steps, n_action_steps 3, diagnostic, training seed 2=push6k_s2_dev99_k1_a3.json" \
  "6000 steps, n_action_steps 1, diagnostic, training seed 2=push6k_s2_dev99_k1_a1.json" \
  "6000 steps, n_action_steps 3, diagnostic=sweep6k_s0_dev99_k6_a3.json" \
  "6000 steps, n_action_steps 1, diagnostic=sweep6k_s0_dev99_k6_a1.json" \
  "6000 steps, n_action_steps 3, diagnostic=pick6k_s0_dev99_k6_a3.json" \
  "6000 steps, n_action_steps 1, diagnostic=pick6k_s0_dev99_k6_a1.json" \
  "6000 steps, n_action_steps 3, diagnostic=shelf6k_s0_dev99_k6_a3.json" \
  "6000 steps, n_action_steps 2, diagnostic=shelf6k_s0_dev99_k6_a2.json" \
  "6000 steps, n_action_steps 1, diagnostic=shelf6k_s0_dev99_k6_a1.json" \
  "6000 steps, n_action_steps 1, action_ensemble gripper, diagnostic=shelf6k_s0_dev99_k6_a1_ens_gripper.json" \
  "6000 steps, n_action_steps 1, action_ensemble gripper, diagnostic, training seed 2=push6k_s2_dev99_k6_a1_ens_gripper.json" \
  "6000 steps, n_action_steps 1, action_ensemble all, diagnostic=shelf6k_s0_dev99_k6_a1_ens_all.json" \
  "6000 steps, n_action_steps 1, action_ensemble all, diagnostic, training seed 2=push6k_s2_dev99_k6_a1_ens_all.json" \
  "MetaWorld, 6000 steps, n_action_steps 3, diagnostic=mw6k_pick-place-wall_dev99_a3.json" \
  "MetaWorld, 6000 steps, n_action_steps 1, diagnostic=mw6k_pick-place-wall_dev99_a1.json" \
  "MetaWorld, 6000 steps, n_action_steps 3, diagnostic=mw6k_soccer_dev99_a3.json" \
  "MetaWorld, 6000 steps, n_action_steps 1, diagnostic=mw6k_soccer_dev99_a1.json" \
  "6000 steps, n_action_steps 1: push on fresh scenes (evaluation seed 30 + training seed)=push6k_s0_fresh30_a1.json" \
  "6000 steps, n_action_steps 1: push on fresh scenes (evaluation seed 30 + training seed)=push6k_s1_fresh31_a1.json" \
  "6000 steps, n_action_steps 1: push on fresh scenes (evaluation seed 30 + training seed)=push6k_s2_fresh32_a1.json" \
  "6000 steps, n_action_steps 1: shelf-place at k 6=shelf6k_s0_s0_k6_a1.json" \
  "6000 steps, n_action_steps 3: sweep-into at k 6, training seed 1=sweep6k_s1_s1_k6_a3.json" \
  "6000 steps, n_action_steps 3: sweep-into at k 6, training seed 2=sweep6k_s2_s2_k6_a3.json" \
  "6000 steps, n_action_steps 1: shelf-place at k 6, training seed 1=shelf6k_s1_s1_k6_a1.json" \
  "6000 steps, n_action_steps 1: shelf-place at k 6, training seed 2=shelf6k_s2_s2_k6_a1.json" \
  "6000 steps, n_action_steps 3, diagnostic: pick-place at k 1=pick6k_s0_dev99_k1_a3.json" \
  "6000 steps, n_action_steps 1, diagnostic: pick-place at k 1=pick6k_s0_dev99_k1_a1.json" \
  "6000 steps, point_scale 10, diagnostic: pick-place at k 1=pick6k_s0_dev99_k1_ps10.json" \
  "6000 steps, point_scale 10, diagnostic: pick-place at k 6=pick6k_s0_dev99_k6_ps10.json" \
  "6000 steps, n_action_steps 3, diagnostic: push at k 1=push6k_s0_dev99_k1_a3.json" \
  "6000 steps, n_action_steps 1, diagnostic: push at k 1=push6k_s0_dev99_k1_a1.json" \
  "6000 steps, point_scale 10, diagnostic: push at k 1=push6k_s0_dev99_k1_ps10.json" \
  "6000 steps, point_scale 10, diagnostic: push at k 6=push6k_s0_dev99_k6_ps10.json" \
  "6000 steps, n_action_steps 3, diagnostic: sweep-into at k 1=sweep6k_s0_dev99_k1_a3.json" \
  "6000 steps, n_action_steps 1, diagnostic: sweep-into at k 1=sweep6k_s0_dev99_k1_a1.json" \
  "6000 steps, point_scale 10, diagnostic: sweep-into at k 1=sweep6k_s0_dev99_k1_ps10.json" \
  "6000 steps, point_scale 10, diagnostic: sweep-into at k 6=sweep6k_s0_dev99_k6_ps10.json" \
  "6000 steps, n_action_steps 3, diagnostic: shelf-place at k 1=shelf6k_s0_dev99_k1_a3.json" \
  "6000 steps, n_action_steps 1, diagnostic: shelf-place at k 1=shelf6k_s0_dev99_k1_a1.json" \
  "6000 steps, point_scale 10, diagnostic: shelf-place at k 1=shelf6k_s0_dev99_k1_ps10.json" \
  "6000 steps, point_scale 10, diagnostic: shelf-place at k 6=shelf6k_s0_dev99_k6_ps10.json" \
  "6000 steps, n_action_steps 1, diagnostic: sweep-into at k 6, training seed 1=sweep6k_s1_dev99_k6_a1.json" \
  "6000 steps, n_action_steps 1, diagnostic: sweep-into at k 6, training seed 2=sweep6k_s2_dev99_k6_a1.json" \
  "6000 steps, point_scale 10, diagnostic: sweep-into at k 6, training seed 1=sweep6k_s1_dev99_k6_ps10.json" \
  "6000 steps, point_scale 10, diagnostic: sweep-into at k 6, training seed 2=sweep6k_s2_dev99_k6_ps10.json" \
  "6000 steps, point_scale 10, point_radius 0.1 m, diagnostic: sweep-into at k 6, training seed 1=sweep6k_s1_dev99_k6_ps10r01.json" \
  --out ../skill.md
