# The continuous known-answer task (envs/targets.py, macd_mamujoco.py --scenario Targets): MACD against MACD-RMCO
# with N = 2, 4, 8 agents of 2-D actions, and 4 agents beside 2 lazy ones, 5 seeds, at small settings. Predictions:
# MACD reaches a normalised return >= 0.9; its gap over RMCO grows with N; lazy agents get near-zero credit.
# Run (and rerun to resume): python benchmark.py --grid results/known_answer/targets.yaml --results-dir results/known_answer --max-concurrent 2 --cpus-per-run 1
name: targets
script: macd_mamujoco
env_ids: [Targets/2x2, Targets/4x2, Targets/8x2, Targets/4x2+2]
variants: {credit: [macd, rmco]}
seeds: [1, 2, 3, 4, 5]
metric: eval/normalized_return
extra: --total-timesteps 2500 --learning-starts 250 --train-every 50 --eval-interval 500 --eval-episodes 16 --seq-len 10 --model-epochs 30 --model-batch-size 64 --model-lr 1e-3 --imag-epochs 2 --imag-batch-size 20 --imag-horizon 5 --ppo-epochs 4 --ppo-minibatch-size 200 --hidden-dim 64 --deter-dim 64 --stoch-groups 8 --stoch-classes 8 --heads 2 --ff-dim 128 --comm-layers 1 --cf-horizon 3 --cf-batch-size 8192 --checkpoint-interval 0
