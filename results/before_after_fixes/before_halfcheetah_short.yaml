# Did the review's fixes change learning on HalfCheetah 2x3? One seed of MACD with the code of commit e46c9f2 (run from its worktree, docs/known_answer.md),
# at R20k's reduced settings (results/paper_round1/fig4_credit.yaml) for half its steps.
# Run: cd <worktree of e46c9f2> && python benchmark.py --grid <main>/results/before_after_fixes/before_halfcheetah_short.yaml --results-dir <main>/results/before_after_fixes --runs-root <main>/runs
name: before_halfcheetah_short
script: macd_mamujoco
env_ids: [HalfCheetah/2x3]
variants: {credit: [macd]}
seeds: [1]
extra: --total-timesteps 10000 --model-epochs 50 --imag-epochs 2 --ppo-epochs 2 --imag-batch-size 4 --checkpoint-interval 2000 --eval-interval 2000 --eval-episodes 3
