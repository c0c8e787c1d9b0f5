#!/usr/bin/env bash
# Local stand-ins for the compose file's base images, made from Debian's packages for
# machines that cannot reach Docker Hub: a debootstrapped bookworm with Python 3.11,
# then PostgreSQL 15 and nginx on it. An image that already exists is kept, so a second
# run costs nothing. Prints the variables that point docker-compose.yml at them.
#   bash deploy/bases/build.sh [PREFIX]   (default prefix: wayfinder-local)
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
prefix="${1:-wayfinder-local}"
python_image="$prefix/python:3.11"
postgres_image="$prefix/postgres:15"
nginx_image="$prefix/nginx:bookworm"

exists() { docker image inspect "$1" >/dev/null 2>&1; }

# The mirror this machine's apt uses: deb822 sources first, then the one-line format.
mirror() {
    local uri
    uri=$(grep -hs -E '^URIs:' /etc/apt/sources.list.d/*.sources | awk '{print $2}' | grep -v security | head -n 1 || true)
    [ -n "$uri" ] || uri=$(grep -hs -E '^deb ' /etc/apt/sources.list /etc/apt/sources.list.d/*.list |
        awk '{for (i = 2; i <= NF; i++) if ($i ~ /^https?:/) {print $i; exit}}' | grep -v security | head -n 1 || true)
    echo "${uri:-http://deb.debian.org/debian}"
}

if ! exists "$python_image"; then
    command -v debootstrap >/dev/null || { echo "debootstrap is not installed" >&2; exit 1; }
    root=$(mktemp -d /var/tmp/wayfinder-rootfs.XXXXXX)
    trap 'rm -rf "$root"' EXIT
    started=$SECONDS
    debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$root" "$(mirror)" \
        >"$root.log" 2>&1 || { tail -n 30 "$root.log" >&2; rm -f "$root.log"; exit 1; }
    rm -f "$root.log"
    # An image needs no package caches, manuals or translations; later apt installs skip them too.
    rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* "$root"/usr/share/doc/* \
        "$root"/usr/share/man/* "$root"/usr/share/info/* "$root"/usr/share/locale/*
    cat >"$root/etc/dpkg/dpkg.cfg.d/01-slim" <<'CFG'
path-exclude=/usr/share/doc/*
path-exclude=/usr/share/man/*
path-exclude=/usr/share/info/*
path-exclude=/usr/share/locale/*
CFG
    tar -C "$root" -c . | docker import \
        --change 'ENV LANG=C.UTF-8' \
        --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'CMD ["python3"]' - "$python_image" >/dev/null
    echo "built $python_image from debootstrap in $((SECONDS - started)) s" >&2
fi
for kind in postgres nginx; do
    image_var="${kind}_image"
    if ! exists "${!image_var}"; then
        started=$SECONDS
        docker build -q --build-arg "DEBIAN_IMAGE=$python_image" -t "${!image_var}" "$here/$kind" >/dev/null
        echo "built ${!image_var} in $((SECONDS - started)) s" >&2
    fi
done
echo "WAYFINDER_BASE_IMAGE=$python_image"
echo "POSTGRES_IMAGE=$postgres_image"
echo "NGINX_IMAGE=$nginx_image"
