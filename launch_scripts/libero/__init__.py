"""Scripted LIBERO experts, their evaluation and the demo generator (run with the LIBERO venv,
launch_scripts/libero_venv.sh):

- expert_eval.py: the expert on a suite's own init states under OpenVLA's conventions;
- make_demos.py: demos on freshly sampled start states, written as `gvla train`'s dataset.

The CLIs put this directory on sys.path and import its modules by their own names (expert,
envs, scene, control, planning, dataset, results). Do not put launch_scripts/ itself on
sys.path: this directory would then shadow the real `libero` package.
"""
