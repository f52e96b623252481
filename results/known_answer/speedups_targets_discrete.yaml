# The discrete known-answer grid at N = 4 rerun with the rollout speed-ups (per-agent id bias,
# written-out Transformer layers, counterfactual random numbers broadcast over the branches, latents sampled by
# inverse CDF): the same distributions, a different random stream, so the same learning within seed noise is
# expected (compare with targets_discrete/, seeds 1-5).
# Run: python benchmark.py --grid results/known_answer/speedups_targets_discrete.yaml --results-dir results/known_answer --max-concurrent 2 --cpus-per-run 1
name: speedups_targets_discrete
script: macd_smac
env_ids: [targets/4x5]
variants: {credit: [macd, rmco]}
seeds: [1, 2, 3, 4, 5]
metric: eval/greedy_normalized_return
extra: --total-timesteps 3000 --learning-starts 100 --train-every 50 --eval-interval 750 --eval-episodes 16 --seq-len 10 --model-epochs 30 --model-batch-size 64 --model-lr 1e-3 --imag-epochs 1 --imag-batch-size 16 --imag-horizon 5 --ppo-epochs 4 --ppo-minibatch-size 200 --hidden-dim 32 --deter-dim 32 --stoch-groups 4 --stoch-classes 4 --heads 2 --ff-dim 64 --comm-layers 1 --cf-horizon 2 --cf-batch-size 8192 --checkpoint-interval 0
