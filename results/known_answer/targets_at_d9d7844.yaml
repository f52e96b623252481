# The grid targets.yaml (same tasks, variants, seeds and settings) run with the scripts of commit d9d7844 (last touched
# by d2eb6d3), the code that issue "Credit above the noise" leaves: the 'after' side of docs/known_answer.md's
# before/after table, beside targets_at_58ee3df.yaml. Run from a worktree of d9d7844 (rerun to resume):
#   git worktree add ../macd-d9d7844 d9d7844 && cd ../macd-d9d7844
#   python benchmark.py --grid ../main/results/known_answer/targets_at_d9d7844.yaml --results-dir ../main/results/known_answer --runs-root ../main/runs --max-concurrent 2 --cpus-per-run 1
name: targets_at_d9d7844
script: macd_mamujoco
env_ids: [Targets/2x2, Targets/4x2, Targets/8x2, Targets/4x2+2]
variants: {credit: [macd, rmco]}
seeds: [1, 2, 3, 4, 5]
metric: eval/normalized_return
extra: --total-timesteps 2500 --learning-starts 250 --train-every 50 --eval-interval 500 --eval-episodes 16 --seq-len 10 --model-epochs 30 --model-batch-size 64 --model-lr 1e-3 --imag-epochs 2 --imag-batch-size 20 --imag-horizon 5 --ppo-epochs 4 --ppo-minibatch-size 200 --hidden-dim 64 --deter-dim 64 --stoch-groups 8 --stoch-classes 8 --heads 2 --ff-dim 128 --comm-layers 1 --cf-horizon 3 --cf-batch-size 8192 --checkpoint-interval 0
