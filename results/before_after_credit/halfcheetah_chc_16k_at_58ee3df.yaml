# Did the credit work move learning on HalfCheetah 2x3? One seed of MACD with the scripts of commit 58ee3df,
# the code before issue "Credit above the noise",
# at round 2's C-HC settings (results/paper_round2/fig4_credit.yaml) for its first 16k env steps. The after side is
# the first 16k steps of MACD seed 1 in results/paper_round3/fig4_credit.yaml (scripts of d9d7844): a run's steps
# before its last iteration do not depend on --total-timesteps (docs/known_answer.md, "Before and after the credit
# work").
# Run (and rerun to resume; checkpoints every 1000 steps), from a worktree of 58ee3df:
#   git worktree add ../macd-58ee3df 58ee3df && cp benchmark.py ../macd-58ee3df/ && cd ../macd-58ee3df
#   python benchmark.py --grid ../main/results/before_after_credit/halfcheetah_chc_16k_at_58ee3df.yaml --results-dir ../main/results/before_after_credit --runs-root ../main/runs --max-concurrent 1 --cpus-per-run 1
name: halfcheetah_chc_16k_at_58ee3df
script: macd_mamujoco
env_ids: [HalfCheetah/2x3]
variants: {credit: [macd]}
seeds: [1]
extra: --total-timesteps 16000 --imag-batch-size 4 --ppo-minibatch-size 500 --checkpoint-interval 1000 --eval-interval 2500 --eval-episodes 4
