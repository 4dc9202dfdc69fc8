# OpenVLA-7B fine-tuned on LIBERO (e.g. openvla/openvla-7b-finetuned-libero-spatial),
# gated VLA-Cache at the paper's θ_m = 0.65. Point `checkpoint` at the snapshot directory
# (or override it: -p checkpoint:=/path/to/snapshot).
/**:
  ros__parameters:
    # A real robot: commands stay off until you have watched /vla/cache_diagnostics and
    # /vla/action and set them on (ros2 param set <node> enable_output true); start with
    # the actions scaled down, as OpenVLA advises for a new robot.
    enable_output: false
    action_scale: 0.5
    watchdog_timeout: 0.5     # s without a frame: a zero twist, the chunk stopped
    checkpoint: /models/openvla-7b-finetuned-libero-spatial
    unnorm_key: libero_spatial
    # A GPU (a binary from launch_scripts/build_cuda.sh): device cuda, dtype auto (bf16, as
    # published). On the CPU, f16 halves the memory f32 needs (~30 GB for the 7B).
    device: cuda
    dtype: auto
    # The pixels the checkpoint was trained and scored on: LIBERO renders 256x256 and the
    # evaluation script (run_libero_eval -> resize_image) JPEG-round-trips and lanczos3-resizes
    # it, as the RLDS builder stored the training frames; then crops 0.9 of the area (the
    # checkpoints were trained with random crops).
    image_pipeline: tf_eval
    center_crop: true
    cache_mode: gated
    margin_threshold: 0.65
    similarity_threshold: 0.996
    max_reused_patches: 120
    task_relevant_patches: 120
    growth_smoothing: 0.55
    stale_image_timeout: 30.0 # s: a 7B step on CPU takes seconds
