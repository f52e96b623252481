# Did the review's fixes change learning on SMAX 2s3z? One seed of MACD with this version's code,
# at R-SMAX's reduced settings (results/paper_round1/table1_2s3z.yaml) for 10k steps, learning every 2000.
# Run: python benchmark.py --grid results/before_after_fixes/after_smax_2s3z_short.yaml --results-dir results/before_after_fixes
name: after_smax_2s3z_short
script: macd_smac
env_ids: [2s3z]
variants: {credit: [macd]}
seeds: [1]
extra: --total-timesteps 10000 --train-every 2000 --imag-epochs 2 --ppo-epochs 2 --imag-batch-size 4 --checkpoint-interval 2000 --eval-interval 5000 --eval-episodes 32
