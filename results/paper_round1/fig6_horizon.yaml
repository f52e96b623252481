# Issue 7, experiment 2 (Fig. 6): the counterfactual horizon H_c on HalfCheetah 2x3 at the reduced configuration
# R20k of fig4_credit.yaml. H_c = 8 is fig4_credit.yaml's macd runs (same flags and seeds: the same runs).
# Run (and rerun to resume): python benchmark.py --grid results/paper_round1/fig6_horizon.yaml --results-dir results/paper_round1
name: fig6_horizon_r20k
script: macd_mamujoco
env_ids: [HalfCheetah/2x3]
variants: {cf_horizon: [0, 1, 4]}
seeds: [1, 2, 3]
extra: --total-timesteps 20000 --model-epochs 50 --imag-epochs 2 --ppo-epochs 2 --imag-batch-size 4 --checkpoint-interval 2000 --eval-interval 2000 --eval-episodes 3
