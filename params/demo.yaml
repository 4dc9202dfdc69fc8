# The embedded checkpoint (the simulator policy trained in this repository): no checkpoint to
# download, gated VLA-Cache.
#   launch_scripts/run_node.sh params/demo.yaml
/**:
  ros__parameters:
    checkpoint: ""            # empty: the embedded checkpoint
    enable_output: true       # the demo drives a simulated arm
    watchdog_timeout: 0.0     # it steps only on actions: nothing moves between frames
    dtype: f32
    # The simulator renders 224x224, the policy's size: both pipelines pass its frames as
    # they are. hf_processor is what the policy was trained with.
    image_pipeline: hf_processor
    cache_mode: gated         # full | vla_cache | gated
    margin_threshold: 0.85    # the sim policy's margins: 5% 0.83, median 0.88 (goal suite): the gate fires on its least sure steps
    similarity_threshold: 0.996
    # max_reused_patches / task_relevant_patches unset: the papers' 120 of 256 scaled to the
    # policy's 8 x 8 grid (30 of 64).
    stale_image_timeout: 1.0  # s
    image_qos_reliability: best_effort
    image_qos_depth: 1
    instruction_qos_reliability: reliable
