# Round 3, experiment 3's choice of Eq. 9's horizon on SMAX 2s3z: H_c = 1, the authors' public SMAC learner
# (../shared/REFERENCE.md section 2, corrected), against the paper's H_c = 8. One seed of MACD at experiment 3's
# schedule (C-SMAX of docs/results.md with a learning phase every 480 env steps instead of 2000: 103 phases in 50k)
# for its first 10k env steps: 20 learning phases, evaluations at 5000 and 10000 steps (32 sampled and 32 greedy
# battles). What it reads: each phase's time, the win rates, and the agents' credit signal-to-noise figure
# (credit/snr_agent*) at each horizon. Beside it, results/known_answer/cf_horizon_discrete.yaml (the discrete
# known-answer task, 5 seeds). Priced from round 2's C-SMAX costs (results/paper_round2/costs_smax_2s3z_1thread.txt:
# 419 s a MACD phase at H_c = 8, 290 s of it Eq. 9, whose rollouts scale with H_c) at about 2.2 h for H_c = 8 and 1 h
# for H_c = 1.
# Run (and rerun to resume; checkpoints every 2000 steps), from a worktree of d9d7844 (round 3's code):
#   git worktree add ../macd-d9d7844 d9d7844 && cd ../macd-d9d7844
#   python benchmark.py --grid ../main/results/paper_round3/cf_horizon_smax_probe.yaml --results-dir ../main/results/paper_round3 --runs-root ../main/runs --max-concurrent 2 --cpus-per-run 1
name: cf_horizon_smax_probe
script: macd_smac
env_ids: [2s3z]
variants: {cf_horizon: [1, 8]}
seeds: [1]
extra: --total-timesteps 10000 --train-every 480 --cf-every imag-epoch --imag-batch-size 10 --ppo-minibatch-size 500 --checkpoint-interval 2000 --eval-interval 5000 --eval-episodes 32
