# Issue 7, experiment 3 (Table 1 on SMAX): MACD against MACD-RMCO on 2s3z at its Table 1 budget of 50k env steps,
# at the reduced configuration R-SMAX (README, Results): learning every 5000 env steps instead of after every
# ~50-step battle (9 learning phases in 50k steps), 4 replayed sequences per imagination epoch, 2 x 2 imagination x
# PPO epochs; everything else the authors' SMAC defaults. About 220 s (MACD) / 97 s (RMCO) per learning phase on one
# thread. Evaluation: 32 greedy battles after every 5000 steps.
# Run (and rerun to resume): python benchmark.py --grid results/paper_round1/table1_2s3z.yaml --results-dir results/paper_round1
name: table1_2s3z_rsmax
script: macd_smac
env_ids: [2s3z]
variants: {credit: [macd, rmco]}
seeds: [1, 2, 3]
extra: --train-every 5000 --imag-epochs 2 --ppo-epochs 2 --imag-batch-size 4 --checkpoint-interval 5000 --eval-interval 5000 --eval-episodes 32
