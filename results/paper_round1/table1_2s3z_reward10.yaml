# Issue 7, experiment 3, second configuration: the grid of table1_2s3z.yaml (R-SMAX, the same flags and seeds)
# with the SMAX reward multiplied by 10 for learning (--reward-scale 10: SMAC's range of 20 per battle, the scale
# the authors' settings were tuned on). Why: at SMAX's own scale (at most 2 per battle, about 0.016 on a damaging
# step) the twohot reward head never resolved the reward in the first grid (README, Results: experiment 3).
# Run (and rerun to resume): python benchmark.py --grid results/paper_round1/table1_2s3z_reward10.yaml --results-dir results/paper_round1
name: table1_2s3z_reward10_rsmax
script: macd_smac
env_ids: [2s3z]
variants: {credit: [macd, rmco]}
seeds: [1, 2, 3]
extra: --reward-scale 10 --train-every 5000 --imag-epochs 2 --ppo-epochs 2 --imag-batch-size 4 --checkpoint-interval 5000 --eval-interval 5000 --eval-episodes 32
