"""Plumbing shared by the gsf_ppo_*.py scripts: env construction, logging, checkpoint I/O, video.

Nothing algorithmic lives here; the VAE, goal space, intrinsic reward and PPO are in each script.
"""
