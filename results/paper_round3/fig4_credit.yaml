# Round 3, experiment 1 (Fig. 4) at the paper's 5 seeds: MACD against MACD-RMCO on HalfCheetah 2x3, 50k env steps,
# at round 2's configuration C-HC (docs/results.md, "The configurations of the second round"; the same flags as
# results/paper_round2/fig4_credit.yaml), with the scripts of commit d9d7844 (last touched by d2eb6d3), the code the
# issues "Credit above the noise" and "Performance, round 3" leave. Not the paper's schedule: README's harness figures
# (C-HC 558-591 s a MACD iteration, 239-252 s an RMCO one, one thread) price C-HC at about 7.7 h and 3.3 h a run,
# 55 core-hours for the 10 runs; the paper's 16 imagined start states a step (the default) quadruple Eq. 9's rollouts,
# 84 % of a default MACD iteration (README), so about 2.7x a C-HC MACD run. MACD seed 1's first 16k steps are also
# issue "Credit above the noise"'s after-probe (beside results/before_after_credit/halfcheetah_chc_16k_at_58ee3df.yaml):
# a run's steps do not depend on --total-timesteps before its last iteration (docs/known_answer.md says how this was
# checked).
# Run (and rerun to resume; checkpoints every 1000 steps), from a worktree of d9d7844:
#   git worktree add ../macd-d9d7844 d9d7844 && cd ../macd-d9d7844
#   python benchmark.py --grid ../main/results/paper_round3/fig4_credit.yaml --results-dir ../main/results/paper_round3 --runs-root ../main/runs --max-concurrent 2 --cpus-per-run 1
name: fig4_credit_chc_round3
script: macd_mamujoco
env_ids: [HalfCheetah/2x3]
variants: {credit: [macd, rmco]}
seeds: [1, 2, 3, 4, 5]
extra: --total-timesteps 50000 --imag-batch-size 4 --ppo-minibatch-size 500 --checkpoint-interval 1000 --eval-interval 2500 --eval-episodes 4
