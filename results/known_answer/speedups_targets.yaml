# The continuous known-answer grid at N = 4, MACD, rerun with the rollout speed-ups (per-agent id bias,
# written-out Transformer layers, counterfactual random numbers broadcast over the branches, latents sampled by
# inverse CDF): the same distributions, a different random stream, so the same learning within seed noise is
# expected (compare with targets/, seeds 1-5).
# Run: python benchmark.py --grid results/known_answer/speedups_targets.yaml --results-dir results/known_answer --max-concurrent 2 --cpus-per-run 1
name: speedups_targets
script: macd_mamujoco
env_ids: [Targets/4x2]
variants: {credit: [macd]}
seeds: [1, 2, 3, 4, 5]
metric: eval/normalized_return
extra: --total-timesteps 2500 --learning-starts 250 --train-every 50 --eval-interval 500 --eval-episodes 16 --seq-len 10 --model-epochs 30 --model-batch-size 64 --model-lr 1e-3 --imag-epochs 2 --imag-batch-size 20 --imag-horizon 5 --ppo-epochs 4 --ppo-minibatch-size 200 --hidden-dim 64 --deter-dim 64 --stoch-groups 8 --stoch-classes 8 --heads 2 --ff-dim 128 --comm-layers 1 --cf-horizon 3 --cf-batch-size 8192 --checkpoint-interval 0
