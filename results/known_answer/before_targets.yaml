# The same settings at N = 4 with the code of commit e46c9f2 (before the review's fixes), its scripts given only the
# known-answer environments and normalised return (the worktree recipe: docs/known_answer.md).
# Run from that worktree: python benchmark.py --grid <main>/results/known_answer/before_targets.yaml --results-dir <main>/results/known_answer --max-concurrent 2 --cpus-per-run 1
name: before_targets
script: macd_mamujoco
env_ids: [Targets/4x2]
variants: {credit: [macd, rmco]}
seeds: [1, 2, 3, 4, 5]
metric: eval/normalized_return
extra: --total-timesteps 2500 --learning-starts 250 --train-every 50 --eval-interval 500 --eval-episodes 16 --seq-len 10 --model-epochs 30 --model-batch-size 64 --model-lr 1e-3 --imag-epochs 2 --imag-batch-size 20 --imag-horizon 5 --ppo-epochs 4 --ppo-minibatch-size 200 --hidden-dim 64 --deter-dim 64 --stoch-groups 8 --stoch-classes 8 --heads 2 --ff-dim 128 --comm-layers 1 --cf-horizon 3 --cf-batch-size 8192 --checkpoint-interval 0
