# The discrete known-answer task (envs/targets.py, macd_smac.py --backend targets): MACD against MACD-RMCO with
# N = 2, 4, 8 agents of 5 actions, and 4 agents beside 2 lazy ones, 5 seeds, at small settings (a run takes a few
# minutes on one core). Predictions: MACD reaches a greedy normalised return >= 0.9; its gap over RMCO grows with N;
# lazy agents get near-zero credit (credit/abs_adv_agent4, 5).
# Run (and rerun to resume): python benchmark.py --grid results/known_answer/targets_discrete.yaml --results-dir results/known_answer --max-concurrent 2 --cpus-per-run 1
name: targets_discrete
script: macd_smac
env_ids: [targets/2x5, targets/4x5, targets/8x5, targets/4x5+2]
variants: {credit: [macd, rmco]}
seeds: [1, 2, 3, 4, 5]
metric: eval/greedy_normalized_return
extra: --total-timesteps 3000 --learning-starts 100 --train-every 50 --eval-interval 750 --eval-episodes 16 --seq-len 10 --model-epochs 30 --model-batch-size 64 --model-lr 1e-3 --imag-epochs 1 --imag-batch-size 16 --imag-horizon 5 --ppo-epochs 4 --ppo-minibatch-size 200 --hidden-dim 32 --deter-dim 32 --stoch-groups 4 --stoch-classes 4 --heads 2 --ff-dim 64 --comm-layers 1 --cf-horizon 2 --cf-batch-size 8192 --checkpoint-interval 0
