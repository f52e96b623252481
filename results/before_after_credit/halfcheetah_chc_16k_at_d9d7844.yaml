# Did the credit work move learning on HalfCheetah 2x3? One seed of MACD with the scripts of commit d9d7844,
# the code that issue "Credit above the noise" leaves (scripts last touched by d2eb6d3),
# at round 2's C-HC settings (results/paper_round2/fig4_credit.yaml) for its first 16k env steps.
# Run (and rerun to resume; checkpoints every 1000 steps), from a worktree of d9d7844:
#   git worktree add ../macd-d9d7844 d9d7844 && cd ../macd-d9d7844
#   python benchmark.py --grid ../main/results/before_after_credit/halfcheetah_chc_16k_at_d9d7844.yaml --results-dir ../main/results/before_after_credit --runs-root ../main/runs --max-concurrent 1 --cpus-per-run 1
name: halfcheetah_chc_16k_at_d9d7844
script: macd_mamujoco
env_ids: [HalfCheetah/2x3]
variants: {credit: [macd]}
seeds: [1]
extra: --total-timesteps 16000 --imag-batch-size 4 --ppo-minibatch-size 500 --checkpoint-interval 1000 --eval-interval 2500 --eval-episodes 4
