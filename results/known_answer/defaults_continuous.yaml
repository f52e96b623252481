# Which actor the continuous learner should have (--actor-mean free: today's tanh-squashed Gaussian; tanh: DreamerV3's
# bounded mean), measured on the known-answer task with 2 agents of 2-D actions (envs/targets.py), MACD, 3 seeds, at
# the small settings of targets.yaml.
# Run (and rerun to resume): python benchmark.py --grid results/known_answer/defaults_continuous.yaml --results-dir results/known_answer --max-concurrent 2 --cpus-per-run 1
name: defaults_continuous
script: macd_mamujoco
env_ids: [Targets/2x2]
variants: {actor_mean: [free, tanh]}
seeds: [1, 2, 3]
metric: eval/normalized_return
extra: --total-timesteps 2500 --learning-starts 250 --train-every 50 --eval-interval 500 --eval-episodes 16 --seq-len 10 --model-epochs 30 --model-batch-size 64 --model-lr 1e-3 --imag-epochs 2 --imag-batch-size 20 --imag-horizon 5 --ppo-epochs 4 --ppo-minibatch-size 200 --hidden-dim 64 --deter-dim 64 --stoch-groups 8 --stoch-classes 8 --heads 2 --ff-dim 128 --comm-layers 1 --cf-horizon 3 --cf-batch-size 8192 --checkpoint-interval 0
