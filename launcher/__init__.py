"""The launcher: `rlhf demo`, the whole system on one machine as child processes."""
