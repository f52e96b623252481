# The grid targets_discrete.yaml (same tasks, variants, seeds and settings) run with the scripts of commit d9d7844 (last touched
# by d2eb6d3), the code that issue "Credit above the noise" leaves: the 'after' side of docs/known_answer.md's
# before/after table, beside targets_discrete_at_58ee3df.yaml. Run from a worktree of d9d7844 (rerun to resume):
#   git worktree add ../macd-d9d7844 d9d7844 && cd ../macd-d9d7844
#   python benchmark.py --grid ../main/results/known_answer/targets_discrete_at_d9d7844.yaml --results-dir ../main/results/known_answer --runs-root ../main/runs --max-concurrent 2 --cpus-per-run 1
name: targets_discrete_at_d9d7844
script: macd_smac
env_ids: [targets/2x5, targets/4x5, targets/8x5, targets/4x5+2]
variants: {credit: [macd, rmco]}
seeds: [1, 2, 3, 4, 5]
metric: eval/greedy_normalized_return
extra: --total-timesteps 3000 --learning-starts 100 --train-every 50 --eval-interval 750 --eval-episodes 16 --seq-len 10 --model-epochs 30 --model-batch-size 64 --model-lr 1e-3 --imag-epochs 1 --imag-batch-size 16 --imag-horizon 5 --ppo-epochs 4 --ppo-minibatch-size 200 --hidden-dim 32 --deter-dim 32 --stoch-groups 4 --stoch-classes 4 --heads 2 --ff-dim 64 --comm-layers 1 --cf-horizon 2 --cf-batch-size 8192 --checkpoint-interval 0
