#!/usr/bin/env bash
# ManiSkill3 needs a Vulkan device even for state-only tasks (it builds render materials).
# Without a GPU that is Mesa's lavapipe, and SAPIEN accepts only a recent one: Debian 12's
# Mesa 22 is rejected, Mesa 25 from bookworm-backports works. Installs it where missing.
set -euo pipefail

icd=/usr/share/vulkan/icd.d/lvp_icd.json
mesa_major() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | cut -d. -f1; }

if [ -f "$icd" ] && [ "$(mesa_major || echo 0)" -ge 25 ] 2>/dev/null && ldconfig -p | grep -q libvulkan.so.1; then
  exit 0
fi
if [ -e /dev/nvidia0 ] || ls /usr/share/vulkan/icd.d/nvidia_icd.json >/dev/null 2>&1; then
  exit 0  # a GPU driver provides Vulkan
fi
if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
  cat >&2 <<MSG
fasa: no suitable Vulkan device for ManiSkill3, and this script cannot install one here
(it needs root and apt-get). Install libvulkan1 and Mesa >= 25's mesa-vulkan-drivers
(Debian 12: from bookworm-backports), or use a GPU driver. Simulator tests will be skipped.
MSG
  exit 0
fi
. /etc/os-release
if [ "${VERSION_CODENAME:-}" = bookworm ] && ! grep -rqs bookworm-backports /etc/apt/sources.list /etc/apt/sources.list.d/; then
  echo "deb http://deb.debian.org/debian bookworm-backports main" > /etc/apt/sources.list.d/fasa-backports.list
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq libvulkan1 >/dev/null
if [ "${VERSION_CODENAME:-}" = bookworm ]; then
  apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers >/dev/null
else
  apt-get install -y -qq mesa-vulkan-drivers >/dev/null
fi
echo "fasa: installed Vulkan (Mesa $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers)) for ManiSkill3"
