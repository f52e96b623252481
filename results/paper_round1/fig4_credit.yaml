# Issue 7, experiment 1 (Fig. 4): MACD against MACD-RMCO on HalfCheetah 2x3, at the reduced configuration
# R20k (README, Results): 50 model updates, 2 x 2 imagination x PPO epochs, 4 replayed sequences per imagination
# epoch, 20k env steps; everything else the paper's defaults.
# Run (and rerun to resume): python benchmark.py --grid results/paper_round1/fig4_credit.yaml --results-dir results/paper_round1
name: fig4_credit_r20k
script: macd_mamujoco
env_ids: [HalfCheetah/2x3]
variants: {credit: [macd, rmco]}
seeds: [1, 2, 3]
extra: --total-timesteps 20000 --model-epochs 50 --imag-epochs 2 --ppo-epochs 2 --imag-batch-size 4 --checkpoint-interval 2000 --eval-interval 2000 --eval-episodes 3
