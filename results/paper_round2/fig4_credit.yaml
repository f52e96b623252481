# Round 2, experiment 1 (Fig. 4): MACD against MACD-RMCO on HalfCheetah 2x3, 50k env steps, at the configuration
# C-HC (docs/results.md, "Second round"): Algorithm 1's updates per iteration kept (100 model updates, 5 imagination
# x 5 PPO epochs x 5 minibatches, Eq. 9 in every PPO epoch), a quarter of the imagined start states
# (--imag-batch-size 4: 160 start states, 2400 imagined states per epoch, minibatches of 500: the same count);
# everything else the defaults. Greedy evaluation every 2500 steps over 4 episodes; checkpoints every 1000 steps.
# Run (and rerun to resume): python benchmark.py --grid results/paper_round2/fig4_credit.yaml --results-dir results/paper_round2 --max-concurrent 2 --cpus-per-run 1
name: fig4_credit_chc
script: macd_mamujoco
env_ids: [HalfCheetah/2x3]
variants: {credit: [macd, rmco]}
seeds: [1, 2, 3]
extra: --total-timesteps 50000 --imag-batch-size 4 --ppo-minibatch-size 500 --checkpoint-interval 1000 --eval-interval 2500 --eval-episodes 4
