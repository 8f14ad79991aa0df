# Hopper-v4 beside the MuJoCo suite's Hopper-v5 (configs/mujoco-suite.yaml's entry, for each version):
# the same budget, warm-up and references, so that --compare lays the two versions side by side
seeds: [0, 1, 2]
envs:
  Hopper-v4:
    frames: 300000
    references: "at 300k: Tianshou SAC 3,388 (Hopper-v3); TD3 paper 2,410 (TD3, Hopper-v1)"
    reference_curves: {tianshou_sac: Hopper, td3_paper_td3: Hopper}  # configs/references.json
    report_at: [100000, 300000]
    overrides:
      - init_random_frames=10000  # both papers' MuJoCo setup: 1e4 uniform warm-up frames
  Hopper-v5:
    frames: 300000
    references: "at 300k: Tianshou SAC 3,388 (Hopper-v3); TD3 paper 2,410 (TD3, Hopper-v1)"
    reference_curves: {tianshou_sac: Hopper, td3_paper_td3: Hopper}
    report_at: [100000, 300000]
    overrides:
      - init_random_frames=10000
