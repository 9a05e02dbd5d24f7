"""Find a Vulkan device for SAPIEN (ManiSkill3's renderer), also on a machine without a GPU.

ManiSkill3 3.0.1 builds render materials even with ``render_backend="none"``, so every
environment needs a Vulkan device. On a CPU-only machine that is Mesa's lavapipe; Mesa 22
(Debian 12) is rejected by SAPIEN, Mesa 25 (``bookworm-backports``) works. ``make setup``
installs it (see the README); this module only points the Vulkan loader at it.
"""

from __future__ import annotations

import os
from pathlib import Path

LAVAPIPE_ICDS = (
    "/usr/share/vulkan/icd.d/lvp_icd.json",
    "/usr/share/vulkan/icd.d/lvp_icd.x86_64.json",
    "/usr/share/vulkan/icd.d/lvp_icd.aarch64.json",
)


def configure_vulkan() -> str | None:
    """Point the loader at lavapipe unless the user already chose a driver; returns the ICD used."""
    for variable in ("VK_ICD_FILENAMES", "VK_DRIVER_FILES"):
        if os.environ.get(variable):
            return os.environ[variable]
    if any(Path(p).exists() for p in ("/usr/share/vulkan/icd.d/nvidia_icd.json", "/etc/vulkan/icd.d/nvidia_icd.json")):
        return None  # a real GPU driver: let the loader pick it
    for icd in LAVAPIPE_ICDS:
        if Path(icd).exists():
            os.environ["VK_ICD_FILENAMES"] = icd
            return icd
    return None


def vulkan_problem() -> str | None:
    """A sentence saying why ManiSkill3 cannot start here, or None when a Vulkan device is there."""
    configure_vulkan()
    try:
        import sapien

        sapien.render.RenderMaterial(base_color=[1, 1, 1, 1])
    except RuntimeError as error:
        return (
            f"no Vulkan device for SAPIEN ({error}); on Debian 12 run `make vulkan` as root "
            "(libvulkan1 + mesa-vulkan-drivers from bookworm-backports)"
        )
    return None
