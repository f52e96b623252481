# The discrete known-answer task at N = 4, with and without 2 lazy agents, MACD with Eq. 9's horizon H_c = 1 (the authors'
# public SMAC learner, ../shared/REFERENCE.md section 2) against the paper's H_c = 8: which to use for SMAX 2s3z in
# docs/results.md's round 3 (the greedy return, and the lazy agents' credit on 4x5+2). Otherwise targets_discrete.yaml.
# Run from a worktree of d9d7844 (round 3's code), beside results/paper_round3/cf_horizon_smax_probe.yaml:
#   git worktree add ../macd-d9d7844 d9d7844 && cd ../macd-d9d7844
#   python benchmark.py --grid ../main/results/known_answer/cf_horizon_discrete.yaml --results-dir ../main/results/known_answer --runs-root ../main/runs --max-concurrent 2 --cpus-per-run 1
name: cf_horizon_discrete
script: macd_smac
env_ids: [targets/4x5, targets/4x5+2]
variants: {cf_horizon: [1, 8]}
seeds: [1, 2, 3, 4, 5]
metric: eval/greedy_normalized_return
extra: --total-timesteps 3000 --learning-starts 100 --train-every 50 --eval-interval 750 --eval-episodes 16 --seq-len 10 --model-epochs 30 --model-batch-size 64 --model-lr 1e-3 --imag-epochs 1 --imag-batch-size 16 --imag-horizon 5 --ppo-epochs 4 --ppo-minibatch-size 200 --hidden-dim 32 --deter-dim 32 --stoch-groups 4 --stoch-classes 4 --heads 2 --ff-dim 64 --comm-layers 1 --cf-horizon 2 --cf-batch-size 8192 --checkpoint-interval 0
