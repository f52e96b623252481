# Did the review's fixes change learning on SMAX 2s3z? One seed of MACD with the code of commit e46c9f2 (run from its worktree, docs/known_answer.md),
# at R-SMAX's reduced settings (results/paper_round1/table1_2s3z.yaml) for 10k steps, learning every 2000.
# Run: cd <worktree of e46c9f2> && python benchmark.py --grid <main>/results/before_after_fixes/before_smax_2s3z_short.yaml --results-dir <main>/results/before_after_fixes --runs-root <main>/runs
name: before_smax_2s3z_short
script: macd_smac
env_ids: [2s3z]
variants: {credit: [macd]}
seeds: [1]
extra: --total-timesteps 10000 --train-every 2000 --imag-epochs 2 --ppo-epochs 2 --imag-batch-size 4 --checkpoint-interval 2000 --eval-interval 5000 --eval-episodes 32
