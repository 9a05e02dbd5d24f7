"""Policies FASA can drive (each implements :class:`fasa.runtime.FASAPolicy`), and their shared parts.

* :mod:`~fasa.policies.diffusion_policy`: the Diffusion Policy family (U-Net or DiT denoiser, DDPM or flow objective);
* :mod:`~fasa.policies.normalization`: the one normalization of a policy's inputs;
* :mod:`~fasa.policies.completion`: filling the state dims only the camera shows;
* :mod:`~fasa.policies.checkpoint`: checkpoint files (safetensors and JSON, never pickle).
"""
