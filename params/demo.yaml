# The embedded demo model: no checkpoint to download, gated VLA-Cache.
#   launch_scripts/run_node.sh params/demo.yaml
/**:
  ros__parameters:
    checkpoint: ""            # empty: the embedded demo checkpoint
    dtype: f32
    cache_mode: gated         # full | vla_cache | gated
    margin_threshold: 0.39    # the demo model's margins are ~0.38-0.55: the cache works, the gate fires now and then
    similarity_threshold: 0.996
    max_reused_patches: 120
    task_relevant_patches: 120
    stale_image_timeout: 1.0  # s
    image_qos_reliability: best_effort
    image_qos_depth: 1
    instruction_qos_reliability: reliable
