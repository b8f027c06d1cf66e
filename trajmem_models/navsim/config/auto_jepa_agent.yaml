# Hydra config of trajmem's Auto-JEPA agent, in the form of NAVSIM's own agent configs.
# Copy it to navsim/planning/script/config/common/agent/ (or add this directory to Hydra's search
# path) and run, for example:
#   python navsim/planning/script/run_pdm_score.py agent=auto_jepa_agent \
#       agent.checkpoints.memory=/path/to/navtrain_memory.h5 ...
# Every path is a trajmem checkpoint (safetensors + JSON) or memory file; see
# trajmem_models/navsim/agent.py and trajmem_models/README.md for the commands that make them.
_target_: trajmem_models.navsim.agent.AutoJEPAAgent
_convert_: 'all'

checkpoints:
  backbone: facebook/vjepa2-vitl-fpc64-256   # a local directory or a name in the local HF cache
  encoder: ${oc.env:TRAJMEM_CACHE,'~/.cache/trajmem'}/stage1/encoder
  predictor: ${oc.env:TRAJMEM_CACHE,'~/.cache/trajmem'}/stage2/predictor
  memory: ${oc.env:TRAJMEM_CACHE,'~/.cache/trajmem'}/navtrain_memory.h5
  scorer: null
  gate: null

k: 300
tau: 0.2
lr: 1e-5
weight_decay: 0.05

trajectory_sampling:
  _target_: nuplan.planning.simulation.trajectory.trajectory_sampling.TrajectorySampling
  _convert_: 'all'
  time_horizon: 4
  interval_length: 0.5
