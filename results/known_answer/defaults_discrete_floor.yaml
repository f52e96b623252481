# Which defaults the discrete learner should have (the floor of the advantage std, --adv-eps 0.01 against defaults_discrete's 1e-4), measured on the known-answer
# task with 4 agents of 5 actions (envs/targets.py), MACD, 2 seeds, at the small known-answer settings.
# Run (and rerun to resume): python benchmark.py --grid results/known_answer/defaults_discrete_floor.yaml --results-dir results/known_answer --max-concurrent 2 --cpus-per-run 1
name: defaults_discrete_floor
script: macd_smac
env_ids: [targets/4x5]
variants: {adv_eps: ["0.01"]}
seeds: [1, 2]
metric: eval/greedy_normalized_return
extra: --total-timesteps 3000 --learning-starts 100 --train-every 50 --eval-interval 750 --eval-episodes 16 --seq-len 10 --model-epochs 30 --model-batch-size 64 --model-lr 1e-3 --imag-epochs 1 --imag-batch-size 16 --imag-horizon 5 --ppo-epochs 4 --ppo-minibatch-size 200 --hidden-dim 32 --deter-dim 32 --stoch-groups 4 --stoch-classes 4 --heads 2 --ff-dim 64 --comm-layers 1 --cf-horizon 2 --cf-batch-size 8192 --checkpoint-interval 0
