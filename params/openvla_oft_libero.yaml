# OpenVLA-OFT on LIBERO (e.g. moojink/openvla-7b-oft-finetuned-libero-spatial), gated
# VLA-Cache at θ_m = 0.50: OFT's parallel decoding gives lower margins than the
# autoregressive model. Point `checkpoint` at the snapshot directory.
/**:
  ros__parameters:
    # A real robot: commands stay off until you have watched /vla/cache_diagnostics and
    # /vla/action and set them on (ros2 param set <node> enable_output true); start with
    # the actions scaled down, as OpenVLA advises for a new robot.
    enable_output: false
    action_scale: 0.5
    watchdog_timeout: 0.5     # s without a frame: a zero twist, the chunk stopped
    checkpoint: /models/openvla-7b-oft-finetuned-libero-spatial
    unnorm_key: libero_spatial
    # A GPU (a binary from launch_scripts/build_cuda.sh): device cuda, dtype auto (bf16, as
    # published). On the CPU, f16 halves the memory f32 needs (~30 GB for the 7B).
    device: cuda
    dtype: auto
    # As OFT's run_libero_eval (prepare_images_for_vla): frames not at 224x224 get the RLDS
    # builder's JPEG round trip and TF lanczos3, then the 0.9-area center crop.
    image_pipeline: tf_eval
    center_crop: true
    cache_mode: gated
    margin_threshold: 0.50
    similarity_threshold: 0.996
    max_reused_patches: 120
    task_relevant_patches: 120
    growth_smoothing: 0.55
    stale_image_timeout: 30.0
