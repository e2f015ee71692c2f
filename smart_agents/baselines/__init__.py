"""The paper's baselines, through the same data, configs, trainer and evaluation as SMART.

- ``Scratch`` and ``CT-single``: ``smart-agents pretrain`` / ``finetune`` with other inputs (a
  random initialisation; the downstream task's own data).
- :mod:`~smart_agents.baselines.dt`: a Decision Transformer pretrained with reward supervision
  (return-to-go tokens in the sequence, action loss), then finetuned.
- :mod:`~smart_agents.baselines.acl`: BERT-style random token masking with a contrastive loss,
  an objective on the Control Transformer.
- :mod:`~smart_agents.baselines.sb3`: Stable-Baselines3 SAC and PPO with ``CnnPolicy``, trained
  online on the same pixel envs; :mod:`~smart_agents.baselines.sac_resume` keeps a SAC run's
  whole learner state so that a killed run goes on where it stopped.
- :mod:`~smart_agents.baselines.table`: the markdown comparison table of every method on a task.
- :mod:`~smart_agents.baselines.cli`: ``smart-agents baseline ...``.

Submodules are imported on use (SB3 and torch are heavy).
"""
