# `offpolicy learning`: the learning benchmark's grid and references.
# Each env trains for `frames` with the defaults of configs/ (plus `overrides`, each with its reason),
# then is evaluated deterministically.
# `algo_overrides` apply to one algo of one env only.
seeds: [0, 1, 2]
envs:
  Pendulum-v1:
    frames: 20000
    references: "RL Zoo at 20k frames: SAC -157, TD3 -152, DDPG -152"
    overrides: []
  InvertedPendulum-v5:
    frames: 25000
    references: "TD3 paper (Fujimoto 2018): 1000 at 15k-25k frames"
    overrides: []
    algo_overrides:
      # The TD3 paper's learning rate (also Stable-Baselines3's TD3 default). With the recommended 3e-4,
      # TD3 reached 497 ± 359 at 25k (183, 1000, 309), and TorchRL's own TD3Loss 248 on seed 0.
      td3: [algo.lr=1e-3]
      # The same rate, as the TD3 paper's own DDPG ("our DDPG") takes it. With 3e-4, DDPG reached
      # 1000 on every seed but lost it: 726 ± 388 at 25k (1000, 177, 1000). With 1e-3: 1000 ± 0,
      # reached at 11k-14k frames and held on all three seeds.
      ddpg: [algo.lr=1e-3]
  HalfCheetah-v5:
    frames: 100000
    references: "TD3 paper: 5514 at 100k; SAC v2 paper ~11250 at 1M; CleanRL 9635 at 1M (v4)"
    reference_curves: {tianshou_sac: HalfCheetah, td3_paper_td3: HalfCheetah}  # configs/references.json
    overrides:
      - init_random_frames=10000  # both papers' MuJoCo setup: 1e4 uniform warm-up frames
    algo_overrides:
      # The TD3 paper's learning rate, as on InvertedPendulum. With the recommended 3e-4, TD3 ended at
      # 4663 ± 584 (4830, 5280, 3879); with 1e-3 at 5663 ± 856 (4688, 5529, 6773), same seeds.
      td3: [algo.lr=1e-3]
