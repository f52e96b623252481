# Round 2, experiment 2 (Fig. 6): the counterfactual horizon H_c in {0, 1} on HalfCheetah 2x3 at experiment 1's
# budget and configuration C-HC (H_c = 8 is experiment 1's MACD runs, fig4_credit_chc).
# Run (and rerun to resume): python benchmark.py --grid results/paper_round2/fig6_horizon.yaml --results-dir results/paper_round2 --max-concurrent 2 --cpus-per-run 1
name: fig6_horizon_chc
script: macd_mamujoco
env_ids: [HalfCheetah/2x3]
variants: {cf_horizon: [0, 1]}
seeds: [1, 2, 3]
extra: --total-timesteps 50000 --imag-batch-size 4 --ppo-minibatch-size 500 --checkpoint-interval 1000 --eval-interval 2500 --eval-episodes 4
