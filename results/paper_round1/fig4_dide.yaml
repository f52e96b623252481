# Issue 7, experiment 1 (Fig. 4): MACD-DIDE at the same reduced configuration R20k as fig4_credit.yaml.
# Run (and rerun to resume): python benchmark.py --grid results/paper_round1/fig4_dide.yaml --results-dir results/paper_round1
name: fig4_dide_r20k
script: macd_mamujoco
env_ids: [HalfCheetah/2x3]
variants: {world_model: [dide]}
seeds: [1, 2, 3]
extra: --total-timesteps 20000 --model-epochs 50 --imag-epochs 2 --ppo-epochs 2 --imag-batch-size 4 --checkpoint-interval 2000 --eval-interval 2000 --eval-episodes 3 --state-error-episodes 64
