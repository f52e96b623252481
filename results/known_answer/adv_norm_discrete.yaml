# Which advantage normalisation the discrete learner should have, measured where it matters: 4 agents of 5 actions
# beside 2 lazy ones (envs/targets.py), MACD, 5 seeds, the settings of targets_discrete.yaml. "std" centres the
# advantages on one mean over all agents, which moves a lazy agent's (raw mean about 0) by the working agents' mean;
# "agent-std" centres each agent on its own mean, so an agent without effect keeps about 0 (same scale for both).
# Run (and rerun to resume): python benchmark.py --grid results/known_answer/adv_norm_discrete.yaml --results-dir results/known_answer --max-concurrent 2 --cpus-per-run 1
name: adv_norm_discrete
script: macd_smac
env_ids: [targets/4x5+2]
variants: {adv_norm: [std, agent-std]}
seeds: [1, 2, 3, 4, 5]
metric: eval/greedy_normalized_return
extra: --total-timesteps 3000 --learning-starts 100 --train-every 50 --eval-interval 750 --eval-episodes 16 --seq-len 10 --model-epochs 30 --model-batch-size 64 --model-lr 1e-3 --imag-epochs 1 --imag-batch-size 16 --imag-horizon 5 --ppo-epochs 4 --ppo-minibatch-size 200 --hidden-dim 32 --deter-dim 32 --stoch-groups 4 --stoch-classes 4 --heads 2 --ff-dim 64 --comm-layers 1 --cf-horizon 2 --cf-batch-size 8192 --checkpoint-interval 0
