#!/usr/bin/env bash
# pip-install.sh PYTHON ARGS...: `pip install ARGS` into PYTHON's environment, through uv, which
# installs the demo's 130 packages in ~15 s where pip takes ~70 s (docs/pipeline.md, "Install").
# uv does not read pip's configuration, so the indexes, find-links and constraints pip is
# configured with (pip.conf, PIP_* variables) are handed to it; where uv cannot be had or fails,
# pip itself installs.
set -euo pipefail
python=$1
shift

pip_flags() {
  # `pip config list` prints scope.key='value' (env scope included); lists are space-separated
  "$python" -m pip config list 2>/dev/null | while IFS= read -r line; do
    key=${line#*.}; key=${key%%=*}
    value=${line#*=}; value=${value#\'}; value=${value%\'}
    case $key in
      index-url) echo "--index-url $value" ;;
      extra-index-url) for url in $value; do echo "--extra-index-url $url"; done ;;
      find-links) for link in $value; do echo "--find-links $link"; done ;;
      constraint) for file in $value; do echo "--constraint $file"; done ;;
    esac
  done | sort -u
}

uv="$(dirname "$python")/uv"
if [ -x "$uv" ] || "$python" -m pip install -q uv >/dev/null 2>&1; then
  # pip weighs every index alike; uv's default takes a package from the first index that has it
  # shellcheck disable=SC2046  # the flags are words
  if "$uv" pip install -q --python "$python" --index-strategy unsafe-best-match \
      $(pip_flags) "$@"; then
    exit 0
  fi
  echo "pip-install.sh: uv failed; installing with pip" >&2
fi
exec "$python" -m pip install -q "$@"
