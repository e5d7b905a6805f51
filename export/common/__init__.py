"""Training helpers split by concern: episode buffers, CSV logs, checkpoints, config loading."""
