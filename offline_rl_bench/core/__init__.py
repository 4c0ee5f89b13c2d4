"""The shared backbone: config loading, the tensor buffer, the Agent base and SAC / TD3."""
