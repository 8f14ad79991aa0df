# Ant-v4 beside the MuJoCo suite's Ant-v5 (configs/mujoco-suite.yaml's entry, for each version):
# the same budget, warm-up and references, so that --compare lays the two versions side by side
seeds: [0, 1, 2]
envs:
  Ant-v4:
    frames: 300000
    references: "at 300k: Tianshou SAC 3,561 (Ant-v3), 3,307 (Tianshou 2025, Ant-v4, stochastic evaluation); TD3 paper 1,953 (TD3, Ant-v1); Ant-v4 leaves its contact forces out (27 values) and out of its reward"
    reference_curves: {tianshou_sac: Ant, tianshou_sac_2025: Ant, td3_paper_td3: Ant}  # configs/references.json
    report_at: [100000, 300000]
    overrides:
      - init_random_frames=10000  # both papers' MuJoCo setup: 1e4 uniform warm-up frames
  Ant-v5:
    frames: 300000
    references: "at 300k: Tianshou SAC 3,561 (Ant-v3); TD3 paper 1,953 (TD3, Ant-v1); Ant-v5 observes its contact forces (105 values; SAC's preset leaves them out: 27)"
    reference_curves: {tianshou_sac: Ant, tianshou_sac_2025: Ant, td3_paper_td3: Ant}
    report_at: [100000, 300000]
    overrides:
      - init_random_frames=10000
