#!/usr/bin/env bash
# Install companion as a systemd service: a system user, a venv under /opt, config under /etc/companion.
#
#   sudo systemd/install.sh [--config configs/pi.yaml] [--no-enable] [--prefix /opt/companion]
#
# Re-running upgrades the package and the unit; an existing /etc/companion/companion.yaml is kept.
set -euo pipefail

here=$(cd "$(dirname "$0")/.." && pwd)
prefix=/opt/companion
etc=/etc/companion
config="$here/configs/pi.yaml"
enable=1
python=${PYTHON:-python3}

while [ $# -gt 0 ]; do
  case "$1" in
    --config) config=$2; shift 2 ;;
    --prefix) prefix=$2; shift 2 ;;
    --no-enable) enable=0; shift ;;
    -h|--help) sed -n '2,6p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option $1" >&2; exit 2 ;;
  esac
done

if [ "$(id -u)" -ne 0 ]; then
  echo "install.sh: run as root (sudo)" >&2
  exit 1
fi
"$python" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' \
  || { echo "install.sh: Python >= 3.11 needed ($python is $("$python" -V 2>&1))" >&2; exit 1; }

# 1. The service user, in the serial (dialout) and camera (video) groups.
if ! id companion >/dev/null 2>&1; then
  useradd --system --user-group --home-dir /var/lib/companion --no-create-home \
    --shell /usr/sbin/nologin --comment "companion flight-control daemon" companion
fi
for g in dialout video; do
  getent group "$g" >/dev/null && usermod -a -G "$g" companion
done

# 2. The virtual environment and the package (a copy, not an editable install).
"$python" -m venv "$prefix/venv"
# Debian's picamera2 (python3-picamera2) is importable only through the system site-packages.
if [ -d /usr/lib/python3/dist-packages/picamera2 ]; then
  "$python" -m venv --system-site-packages "$prefix/venv"
fi
"$prefix/venv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade "$here"
install -m 0644 "$here/README.md" "$prefix/README.md"

# 3. Configuration: keep an existing companion.yaml; always refresh the shipped examples and scenarios.
install -d -m 0755 "$etc" "$etc/scenarios" "$etc/missions"
install -m 0644 "$here"/configs/*.yaml "$etc/"
install -m 0644 "$here"/configs/scenarios/*.yaml "$etc/scenarios/"
if [ -d "$here/configs/missions" ]; then
  install -m 0644 "$here"/configs/missions/* "$etc/missions/"
fi
if [ ! -e "$etc/companion.yaml" ]; then
  install -m 0640 -g companion "$config" "$etc/companion.yaml"
fi
"$prefix/venv/bin/companion" config check --config "$etc/companion.yaml"

# 4. The unit.
sed "s#/opt/companion/venv#$prefix/venv#g" "$here/systemd/companion.service" >/etc/systemd/system/companion.service
chmod 0644 /etc/systemd/system/companion.service
if command -v systemctl >/dev/null && [ -d /run/systemd/system ]; then
  systemctl daemon-reload
  if [ "$enable" -eq 1 ]; then
    systemctl enable --now companion.service
    echo "companion installed and started: systemctl status companion; journalctl -u companion -f"
  else
    echo "companion installed: systemctl enable --now companion"
  fi
else
  echo "companion installed (no running systemd here: start it with systemctl on the target)"
fi
