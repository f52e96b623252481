# Issue 7, experiment 3 (Table 1 on SMAX): MACD against MACD-RMCO on 3s_vs_5z at its Table 1 budget of 200k env
# steps, at R-SMAX (README, Results) with the same 9 learning phases as 2s3z: learning every 20000 env steps
# instead of after every battle, 4 replayed sequences per imagination epoch, 2 x 2 imagination x PPO epochs;
# everything else the authors' SMAC defaults. About 131 s (MACD) / 65 s (RMCO) per learning phase on one thread.
# Evaluation: 32 greedy battles after every 20000 steps.
# Run (and rerun to resume): python benchmark.py --grid results/paper_round1/table1_3s_vs_5z.yaml --results-dir results/paper_round1
name: table1_3s_vs_5z_rsmax
script: macd_smac
env_ids: [3s_vs_5z]
variants: {credit: [macd, rmco]}
seeds: [1, 2, 3]
extra: --train-every 20000 --imag-epochs 2 --ppo-epochs 2 --imag-batch-size 4 --checkpoint-interval 20000 --eval-interval 20000 --eval-episodes 32
