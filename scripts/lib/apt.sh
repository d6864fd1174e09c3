# Sourced by the scripts: `apt_install_missing WHO PACKAGE…` installs, with apt, those of the
# Debian packages that are not installed yet (nothing, and no apt call, when all are). WHO
# names the script in the one line it prints.
apt_install_missing() {
  local who=$1 p missing=() sudo=""
  shift
  for p in "$@"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  ((${#missing[@]})) || return 0
  echo "$who: installing ${missing[*]}"
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
}
