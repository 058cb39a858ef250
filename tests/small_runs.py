"""Config overrides that keep end-to-end ``taichi-remix fuse`` runs in tests small and fast."""

SMALL_SEARCH = ["--set", "tracking.pst_sizes=[1024, 512, 256]", "--set", "tracking.templates_per_size=1",
                "--set", "moving_volume.voxel_size=0.02"]
"""Fewer, smaller particle swarm templates and 2 cm moving-volume voxels."""

SMALL_MAPPING = ["--set", "mapping.warmup_iterations=6", "--set", "mapping.iterations=2", "--set",
                 "mapping.rays_per_step=256", "--set", "mapping.current_frame_rays=64", "--set",
                 "mapping.final_iterations=3"]
"""A few mapping steps of few rays: 6 warm-up, 2 per mapping round, 3 final."""
