# Round 2, experiment 3 (Table 1 on SMAX): MACD against MACD-RMCO on 2s3z at its Table 1 budget of 50k env steps, at
# the configuration C-SMAX (docs/results.md, "Second round"): each learning phase keeps the authors' SMAC schedule
# (60 model updates, 4 imagination x 5 PPO epochs) and their SMAC learner's Eq. 9 once per imagination epoch
# (--cf-every imag-epoch), with a quarter of the imagined start states (--imag-batch-size 10: 200 start states,
# 3000 imagined states per epoch, minibatches of 500: the same count) and a learning phase every 2000 env steps
# (about 40 battles; the authors learn after every battle: 25 phases here against about 1000). Evaluation every
# 5000 steps: 32 battles with sampled actions (Table 1's measure) and 32 greedy ones.
# Run (and rerun to resume): python benchmark.py --grid results/paper_round2/table1_2s3z.yaml --results-dir results/paper_round2 --max-concurrent 2 --cpus-per-run 1
name: table1_2s3z_csmax
script: macd_smac
env_ids: [2s3z]
variants: {credit: [macd, rmco]}
seeds: [1, 2, 3]
extra: --total-timesteps 50000 --train-every 2000 --cf-every imag-epoch --imag-batch-size 10 --ppo-minibatch-size 500 --checkpoint-interval 2000 --eval-interval 5000 --eval-episodes 32
