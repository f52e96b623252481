# Round 3, experiment 3 (Table 1 on SMAX): MACD against MACD-RMCO on 2s3z, 50k env steps, 3 seeds each (the issue's
# minimum: 5 are not affordable, docs/results.md "Third round" prices it), with the scripts of commit d9d7844.
# Round 2's C-SMAX (results/paper_round2/table1_2s3z.yaml: each learning phase the authors' SMAC schedule, Eq. 9 once
# per imagination epoch, a quarter of the imagined start states) with two changes:
# - a learning phase every 480 env steps (about 10 battles) instead of 2000: 104 phases in 50k (round 2: 24; the
#   authors learn after every battle, about 1000);
# - Eq. 9's horizon H_c = 1, the authors' public SMAC learner's (../shared/REFERENCE.md section 2), chosen over the
#   paper's 8 by results/known_answer/cf_horizon_discrete.yaml (docs/known_answer.md, "Eq. 9's horizon") and
#   results/paper_round3/cf_horizon_smax_probe.yaml: at 8 the agents' credit is mostly noise (the working agents'
#   snr 1 on the discrete task against 13 at H_c = 1; 0.05-0.19 on 2s3z after its first two phases against
#   0.53-2.86) and a phase costs about 3x as much.
# Evaluation every 5000 steps: 32 battles with sampled actions (Table 1's measure) and 32 greedy ones.
# Run (and rerun to resume; checkpoints every 1000 steps), from a worktree of d9d7844:
#   git worktree add ../macd-d9d7844 d9d7844 && cd ../macd-d9d7844
#   python benchmark.py --grid ../main/results/paper_round3/table1_2s3z.yaml --results-dir ../main/results/paper_round3 --runs-root ../main/runs --max-concurrent 2 --cpus-per-run 1
name: table1_2s3z_csmax_round3
script: macd_smac
env_ids: [2s3z]
variants: {credit: [macd, rmco]}
seeds: [1, 2, 3]
extra: --total-timesteps 50000 --train-every 480 --cf-every imag-epoch --imag-batch-size 10 --ppo-minibatch-size 500 --cf-horizon 1 --checkpoint-interval 1000 --eval-interval 5000 --eval-episodes 32
