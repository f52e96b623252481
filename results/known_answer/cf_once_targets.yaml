# The continuous known-answer grid at N = 4, MACD, with Eq. 9 computed once per imagination epoch
# (--cf-every imag-epoch, the authors' SMAC learner) instead of in every PPO epoch (Algorithm 1, line 17):
# does computing the credit once cost learning? Compare with speedups_targets/ (same flags, seeds 1-5).
# Run: python benchmark.py --grid results/known_answer/cf_once_targets.yaml --results-dir results/known_answer --max-concurrent 2 --cpus-per-run 1
name: cf_once_targets
script: macd_mamujoco
env_ids: [Targets/4x2]
variants: {credit: [macd]}
seeds: [1, 2, 3, 4, 5]
metric: eval/normalized_return
extra: --total-timesteps 2500 --learning-starts 250 --train-every 50 --eval-interval 500 --eval-episodes 16 --seq-len 10 --model-epochs 30 --model-batch-size 64 --model-lr 1e-3 --imag-epochs 2 --imag-batch-size 20 --imag-horizon 5 --ppo-epochs 4 --ppo-minibatch-size 200 --hidden-dim 64 --deter-dim 64 --stoch-groups 8 --stoch-classes 8 --heads 2 --ff-dim 128 --comm-layers 1 --cf-horizon 3 --cf-batch-size 8192 --checkpoint-interval 0 --cf-every imag-epoch
