#!/usr/bin/env bash
# Makes Debian's chromium available for the dashboard's headless-browser test
# (services/coordinator/tests/integration/dashboard_browser.rs). Installs it with apt-get only when /usr/bin/chromium is
# missing, so a machine that has it pays nothing. Needs root to install; without root it says
# so and leaves the test to report the missing browser.
set -euo pipefail

if [[ -x /usr/bin/chromium ]]; then
    exit 0
fi
if [[ $(id -u) -ne 0 ]]; then
    echo "install-chromium: /usr/bin/chromium is missing and installing it needs root" >&2
    exit 1
fi
echo "install-chromium: installing chromium (apt-get)" >&2
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends chromium >/dev/null
# The downloaded packages are not needed once installed (CI disks are small).
apt-get clean
/usr/bin/chromium --version >&2
