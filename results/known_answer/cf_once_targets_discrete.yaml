# The discrete known-answer grid at N = 4, MACD, with Eq. 9 computed once per imagination epoch
# (--cf-every imag-epoch, the authors' SMAC learner) instead of in every PPO epoch (Algorithm 1, line 17):
# does computing the credit once cost learning? Compare with speedups_targets_discrete/ (same flags, seeds 1-5).
# Run: python benchmark.py --grid results/known_answer/cf_once_targets_discrete.yaml --results-dir results/known_answer --max-concurrent 2 --cpus-per-run 1
name: cf_once_targets_discrete
script: macd_smac
env_ids: [targets/4x5]
variants: {credit: [macd]}
seeds: [1, 2, 3, 4, 5]
metric: eval/greedy_normalized_return
extra: --total-timesteps 3000 --learning-starts 100 --train-every 50 --eval-interval 750 --eval-episodes 16 --seq-len 10 --model-epochs 30 --model-batch-size 64 --model-lr 1e-3 --imag-epochs 1 --imag-batch-size 16 --imag-horizon 5 --ppo-epochs 4 --ppo-minibatch-size 200 --hidden-dim 32 --deter-dim 32 --stoch-groups 4 --stoch-classes 4 --heads 2 --ff-dim 64 --comm-layers 1 --cf-horizon 2 --cf-batch-size 8192 --checkpoint-interval 0 --cf-every imag-epoch
