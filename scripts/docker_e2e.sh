#!/usr/bin/env bash
# The Docker one-shot, built and run for real: starts a private Docker engine, builds the
# image and runs the README's exact `docker build ... && docker run ...` line from the
# repository root, then again as uid 4321 in a clone of HEAD without ./runs, checks each run
# folder (traces.h5 complete, summary.json ok with the commit, fig1..fig4, owner), removes
# them, then stops the engine and undoes what it changed on the host (daemon, mounts,
# iptables rules and chains, the docker0 bridge, ip_forward), also on failure or a signal.
#
#   bash scripts/docker_e2e.sh               # as root (dockerd needs it); used by .ci/run
#   bash scripts/docker_e2e.sh --print-line  # the README line it runs (tests/project/test_docker.py)
#
# Exit codes: 0 the image was built and the run checked; 1 a failure of the build, the run or
# the check; 77 skipped, the engine cannot run here (the reason is printed: not root, no
# cgroups, apt cannot install docker.io, dockerd does not start...).
#
# The engine: Debian's docker.io (installed with apt-get when dockerd is absent), its data
# root (a tmpfs where possible), exec root, socket, pidfile and log in a temporary folder;
# DOCKER_HOST points the README's `docker` at it. The base image: the
# Dockerfile's FROM image is pulled; when no registry is reachable, a stand-in with the same
# tag is built from Debian packages (debootstrap --variant=minbase, the host's apt mirror,
# python3 + venv + pip, the EXTERNALLY-MANAGED marker removed, the host's local CA
# certificates trusted). Its tarball is cached in $MMCTL_DOCKER_CACHE (default
# ~/.cache/mmctl-docker, outside the repository), so a second run only imports it.
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$PWD

SKIPPED=77
log() { printf 'docker_e2e [%4ss] %s\n' "$SECONDS" "$*"; }
skip() { printf 'docker_e2e: SKIPPED: %s\n' "$*" >&2; exit "$SKIPPED"; }
fail() { printf 'docker_e2e: FAILED: %s\n' "$*" >&2; exit 1; }
child=""
in_bg() {  # "$@" in the background, waited for: a signal ends the wait (and the cleanup stops it)
  local rc=0
  "$@" </dev/null &
  child=$!
  wait "$child" || rc=$?
  child=""
  return "$rc"
}

# The README's Docker line: the one fenced line with `docker run` in the Quick start section
# (from "## Quick start" to the next "## " heading; tests/project/test_docker.py reads it the same way).
readme_docker_line() {
  awk '/^## Quick start/ {s = 1; next}
       s && /^## / {exit}
       s && /^```/ {f = !f; next}
       s && f && /docker run/ {sub(/^[ \t]+/, ""); sub(/[ \t]+$/, ""); print}' README.md
}
line="$(readme_docker_line)"
[ -n "$line" ] && [ "$(printf '%s\n' "$line" | wc -l)" -eq 1 ] \
  || fail "README.md: expected exactly one 'docker run' line in the Quick start section"
if [ "${1:-}" = "--print-line" ]; then
  printf '%s\n' "$line"
  exit 0
fi

# ---- can an engine run here? -------------------------------------------------------------
[ "$(uname -s)" = Linux ] || skip "not Linux ($(uname -s))"
[ "$(id -u)" -eq 0 ] || skip "not root (uid $(id -u)): dockerd needs root (rootless mode is not tried)"
grep -qw cgroup2 /proc/mounts || grep -qw cgroup /proc/mounts || skip "no cgroup file system mounted"
export DEBIAN_FRONTEND=noninteractive
apt_install() {  # packages...; a failure is a skip: the engine cannot be had here
  command -v apt-get >/dev/null || skip "$* not installed and no apt-get"
  log "apt-get install $*"
  local out
  if [ -z "${apt_updated:-}" ]; then
    out="$(apt-get update -qq 2>&1)" || skip "apt-get update failed: $(tail -n1 <<<"$out")"
    apt_updated=1
  fi
  out="$(apt-get install -y -qq --no-install-recommends "$@" 2>&1)" \
    || skip "apt-get install $* failed: $(tail -n1 <<<"$out")"
}
command -v dockerd >/dev/null || apt_install docker.io
command -v docker >/dev/null || apt_install docker.io
for tool in iptables-save ip findmnt; do
  command -v "$tool" >/dev/null || skip "$tool not found"
done

# ---- the temporary engine and the cleanup trap -------------------------------------------
ipt_snapshot() {  # file: "table line" for every chain (name policy) and rule, counters dropped
  local cmd=$1
  "$cmd-save" 2>/dev/null | awk '/^\*/ {t = substr($0, 2); next}
    /^:/ {print t, $1, $2; next}
    /^-A / {print t, $0}'
}
ipt_undo() {  # removes the rules and chains added since the snapshot, restores the policies
  # (a table that did not exist before is left with its built-in chains empty, policy ACCEPT)
  local cmd=$1 t
  [ -f "$tmp/$cmd.before" ] || return 0
  ipt_snapshot "$cmd" >"$tmp/$cmd.after"
  for t in $(cut -d' ' -f1 "$tmp/$cmd.after" | sort -u); do
    awk -v t="$t" -v before="$tmp/$cmd.before" -v policies="$tmp/$cmd.policy.$t" '
      BEGIN { while ((getline l < before) > 0) { seen[l] = 1; split(l, f, " ")
                if (f[1] == t && f[2] ~ /^:/) old[substr(f[2], 2)] = f[3] } }
      { split($0, f, " "); if (f[1] != t) next
        if (f[2] ~ /^:/) { c = substr(f[2], 2)
          if (f[3] != "-" && !(c in old)) old[c] = "ACCEPT"  # built-in chain of a new table
          if (!(c in old)) newc[++nn] = c
          else if (f[3] != old[c]) print c, old[c] > policies
        } else if (!($0 in seen) && (f[3] in old)) { r = substr($0, length(t) + 2)
          sub(/^-A /, "-D ", r); del[++nd] = r } }
      END { printf "" > policies
        if (nd + nn == 0) exit
        print "*" t
        for (i = nd; i >= 1; i--) print del[i]
        for (i = 1; i <= nn; i++) print "-F " newc[i]
        for (i = 1; i <= nn; i++) print "-X " newc[i]
        print "COMMIT" }' "$tmp/$cmd.after" >"$tmp/$cmd.undo.$t"
    if [ -s "$tmp/$cmd.undo.$t" ] && ! "$cmd-restore" --noflush <"$tmp/$cmd.undo.$t"; then
      echo "docker_e2e: could not undo the $cmd $t changes:" >&2
      cat "$tmp/$cmd.undo.$t" >&2
    fi
    while read -r chain policy; do "$cmd" -t "$t" -P "$chain" "$policy"; done <"$tmp/$cmd.policy.$t"
  done
  # nothing that was there has gone, nothing is left but empty built-in chains of new tables
  ipt_snapshot "$cmd" >"$tmp/$cmd.final"
  if comm -3 <(sort "$tmp/$cmd.before") <(sort "$tmp/$cmd.final") \
      | grep -vE '^	[a-z]+ :[A-Z]+ ACCEPT$' >"$tmp/$cmd.left"; then
    echo "docker_e2e: $cmd is not as before the engine started (< before, > now):" >&2
    sed -e 's/^\t/> /' -e 't' -e 's/^/< /' "$tmp/$cmd.left" >&2
    cleanup_failed=1
  fi
}

cleanup() {
  local rc=$? i
  trap - EXIT INT TERM
  set +e +o pipefail  # every step of the cleanup runs, whatever fails before it
  cleanup_failed=0
  if [ -n "$child" ] && kill -0 "$child" 2>/dev/null; then  # a build or run cut short
    log "stopping the interrupted command (pid $child)"
    kill -TERM -- "-$child" 2>/dev/null || kill -TERM "$child" 2>/dev/null
    for ((i = 0; i < 100; i++)); do kill -0 "$child" 2>/dev/null || break; sleep 0.1; done
    kill -KILL -- "-$child" 2>/dev/null || kill -KILL "$child" 2>/dev/null
  fi
  if [ -n "$dockerd_pid" ] && kill -0 "$dockerd_pid" 2>/dev/null; then
    log "stopping dockerd (pid $dockerd_pid)"
    kill -TERM "$dockerd_pid" 2>/dev/null || true
    for ((i = 0; i < 300; i++)); do kill -0 "$dockerd_pid" 2>/dev/null || break; sleep 0.1; done
    if kill -0 "$dockerd_pid" 2>/dev/null; then
      echo "docker_e2e: dockerd did not stop in 30 s; killing its process group" >&2
      kill -KILL -- "-$dockerd_pid" 2>/dev/null || true
    fi
    wait "$dockerd_pid" 2>/dev/null || true
    log "dockerd stopped"
  fi
  if [ -n "$dockerd_pid" ] && kill -0 -- "-$dockerd_pid" 2>/dev/null; then  # containerd, shims
    kill -TERM -- "-$dockerd_pid" 2>/dev/null || true
    for ((i = 0; i < 100; i++)); do kill -0 -- "-$dockerd_pid" 2>/dev/null || break; sleep 0.1; done
    kill -KILL -- "-$dockerd_pid" 2>/dev/null || true
  fi
  # containerd shims detach from dockerd's process group; they name the temporary folder
  for ((i = 0; i < 50; i++)); do
    left="$(pgrep -f -- "$tmp/" | grep -vx "$$" || true)"
    [ -n "$left" ] || break
    [ "$i" -eq 20 ] && echo "docker_e2e: stopping leftover processes of the engine: $left" >&2
    [ "$i" -ge 20 ] && kill -KILL $left 2>/dev/null
    sleep 0.1
  done
  findmnt -rn -o TARGET | grep -F "$tmp/" | sort -r | while read -r m; do
    umount -l "$m" 2>/dev/null || true
  done
  log "undoing the network changes"
  for cmd in iptables ip6tables; do ipt_undo "$cmd"; done
  if [ "$bridge_before" -eq 0 ] && ip link show docker0 >/dev/null 2>&1; then
    ip link delete docker0 || cleanup_failed=1
  fi
  if [ -n "$forward_before" ] && [ "$(cat /proc/sys/net/ipv4/ip_forward)" != "$forward_before" ]; then
    echo "$forward_before" >/proc/sys/net/ipv4/ip_forward || cleanup_failed=1
  fi
  if [ -f "$tmp/runs.before" ]; then  # the run folders the README line wrote into the repository
    ls -1 "$repo/runs" 2>/dev/null | sort | comm -13 "$tmp/runs.before" - | while read -r d; do
      rm -rf "${repo:?}/runs/$d"
    done
  fi
  log "removing $tmp"
  rm -rf --one-file-system "$tmp" || cleanup_failed=1
  if [ "$cleanup_failed" -ne 0 ]; then
    echo "docker_e2e: FAILED: the host is not as it was before the engine started" >&2
    [ "$rc" -eq 0 ] && rc=1
  fi
  log "cleaned up (exit $rc)"
  exit "$rc"
}
tmp="$(mktemp -d /tmp/mmctl-e2e.XXXXXX)"
export DOCKER_HOST="unix://$tmp/docker.sock" DOCKER_CONFIG="$tmp/cli"
dockerd_pid="" bridge_before=1 forward_before=""
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM
for cmd in iptables ip6tables; do  # the host's state before the engine starts
  if command -v "$cmd-save" >/dev/null; then ipt_snapshot "$cmd" >"$tmp/$cmd.before"; fi
done
ip link show docker0 >/dev/null 2>&1 || bridge_before=0
forward_before="$(cat /proc/sys/net/ipv4/ip_forward 2>/dev/null || echo '')"

# ---- start the engine ---------------------------------------------------------------------
# the data root on a tmpfs where possible: deleting a few GB of image layers from disk takes
# longer than building them, unmounting a tmpfs takes no time (memory: about 2 GB)
mkdir -p "$tmp/data"
if mount -t tmpfs -o size=12g,mode=0710 mmctl-e2e "$tmp/data" 2>/dev/null; then where="a tmpfs"
else where="disk"; fi
log "starting dockerd (data root on $where and exec root in $tmp)"
setsid dockerd --data-root "$tmp/data" --exec-root "$tmp/exec" --pidfile "$tmp/dockerd.pid" \
  --host "$DOCKER_HOST" >"$tmp/dockerd.log" 2>&1 </dev/null &
dockerd_pid=$!
deadline=$((SECONDS + 60))
until docker info >/dev/null 2>&1; do
  if ! kill -0 "$dockerd_pid" 2>/dev/null; then
    skip "dockerd exited at start: $(grep -m1 -iE 'level=(fatal|error)|failed' "$tmp/dockerd.log" || tail -n1 "$tmp/dockerd.log")"
  fi
  [ "$SECONDS" -lt "$deadline" ] || skip "dockerd did not answer within 60 s"
  sleep 0.2
done
pid_file="$(cat "$tmp/dockerd.pid" 2>/dev/null || true)"
[ "$pid_file" = "$dockerd_pid" ] || fail "dockerd's pidfile says ${pid_file:-nothing}, not $dockerd_pid"
log "dockerd $(docker version -f '{{.Server.Version}}') answers (pid $dockerd_pid)"

# ---- the base image -----------------------------------------------------------------------
base="$(awk 'toupper($1) == "FROM" {print $2; exit}' Dockerfile)"
[ -n "$base" ] || fail "Dockerfile: no FROM line"
if timeout 120 docker pull -q "$base" >"$tmp/pull.log" 2>&1; then
  log "pulled $base"
else
  log "cannot pull $base ($(tail -n1 "$tmp/pull.log" | cut -c1-120)); using a Debian stand-in"
  codename="$(. /etc/os-release && echo "${VERSION_CODENAME:-}")"
  [ -n "$codename" ] || fail "no VERSION_CODENAME in /etc/os-release (the stand-in needs a Debian host)"
  # the host's mirror for its release: one-line sources ("deb [opts] URI suite ...") or deb822
  mirror="$( { cat /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null || true; } \
    | sed -E 's/\[[^]]*\]//' | awk -v s="$codename" '$1 == "deb" && $3 == s {print $2; exit}')"
  if [ -z "$mirror" ]; then
    mirror="$( { cat /etc/apt/sources.list.d/*.sources 2>/dev/null || true; } | awk -v s="$codename" '
      /^[ \t]*$/ { if (ok && uri != "") { print uri; exit } ok = 0; uri = ""; next }
      /^URIs:/ { uri = $2 } /^Suites:/ { for (i = 2; i <= NF; i++) if ($i == s) ok = 1 }
      END { if (ok && uri != "") print uri }' | head -n1)"
  fi
  [ -n "$mirror" ] || fail "no apt source for $codename in /etc/apt/sources.list{,.d}"
  packages=python3,python3-venv,python3-pip,python-is-python3,ca-certificates
  cas="$(find /usr/local/share/ca-certificates -type f -name '*.crt' 2>/dev/null | sort)"
  key="$( { echo "recipe 1 $codename $mirror $packages $base"; [ -z "$cas" ] || cat $cas; } \
    | sha256sum | cut -c1-16)"
  cache="${MMCTL_DOCKER_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/mmctl-docker}"
  tarball="$cache/base-$codename-$key.tar"
  if [ -f "$tarball" ]; then
    log "stand-in base from the cache: $tarball"
  else
    command -v debootstrap >/dev/null || apt_install debootstrap
    rootfs="$tmp/rootfs"
    log "debootstrap --variant=minbase $codename from $mirror (+ $packages)"
    in_bg timeout 1800 debootstrap --variant=minbase --include="$packages" "$codename" "$rootfs" \
      "$mirror" >"$tmp/debootstrap.log" 2>&1 || { tail -n 20 "$tmp/debootstrap.log" >&2; fail "debootstrap"; }
    if [ -n "$cas" ]; then  # the host's local CAs (pip inside the build reaches the index through them)
      mkdir -p "$rootfs/usr/local/share/ca-certificates"
      cp $cas "$rootfs/usr/local/share/ca-certificates/"
      chroot "$rootfs" update-ca-certificates >/dev/null 2>&1 || fail "update-ca-certificates in the stand-in"
    fi
    rm -f "$rootfs"/usr/lib/python3*/EXTERNALLY-MANAGED
    rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
    want="$(printf '%s\n' "$base" | sed -n 's/^python:\([0-9]*\.[0-9]*\).*/\1/p')"
    have="$(chroot "$rootfs" python -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
    [ -z "$want" ] || [ "$want" = "$have" ] \
      || fail "the stand-in has Python $have, the Dockerfile's base is $base"
    mkdir -p "$cache"
    tar -C "$rootfs" --numeric-owner -cf "$tarball.partial" . && mv "$tarball.partial" "$tarball"
    rm -rf --one-file-system "$rootfs"
    log "stand-in base cached: $tarball ($(du -h "$tarball" | cut -f1))"
  fi
  docker import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' --change 'CMD ["python3"]' \
    --change "LABEL org.mmctl.stand-in=debootstrap-$codename-$key" \
    "$tarball" "$base" >/dev/null || fail "docker import of the stand-in base"
  log "stand-in base imported as $base"
fi

# ---- the run folder -------------------------------------------------------------------------
check_run_folder() {  # dir uid gid commit: complete trace, summary ok, figures, owner, commit
  local dir=$1 uid=$2 gid=$3 commit=$4 f missing="" owner
  for f in config.yaml traces.h5 summary.json fig1.png fig2.png fig3.png fig4.png; do
    [ -s "$dir/$f" ] || missing="$missing $f"
  done
  [ -z "$missing" ] || fail "$dir lacks:$missing"
  owner="$(find "$dir" ! -uid "$uid" | head -n3)"
  [ -z "$owner" ] || fail "not owned by uid $uid (the --user of the README line): $owner"
  # read with the image's own Python (h5py is there; the host needs nothing)
  docker run --rm --user "$uid:$gid" -v "$dir:/run:ro" -e "COMMIT=$commit" \
    --entrypoint python mmctl -c '
import json, os, sys
import h5py
with h5py.File("/run/traces.h5", "r") as f:
    complete = bool(f.attrs.get("complete"))
    trace_commit = json.loads(f.attrs["provenance"]).get("git_commit")
s = json.load(open("/run/summary.json"))
status, commit = s.get("status"), s["provenance"].get("git_commit")
print("traces.h5: complete=%s; summary.json: status=%s; git_commit=%s" % (complete, status, commit))
errors = []
if not complete:
    errors.append("traces.h5 is not complete")
if status != "ok":
    errors.append("summary.json status is %r" % status)
if os.environ["COMMIT"] and commit != os.environ["COMMIT"]:
    errors.append("git_commit is %r, HEAD is %s" % (commit, os.environ["COMMIT"]))
if trace_commit != commit:
    errors.append("the provenance of the trace and of summary.json differ")
if errors:
    sys.exit("; ".join(errors))
' || fail "the run folder check of $dir"
}

# ---- the README's line, verbatim, from the repository root --------------------------------
before_status="$(git status --porcelain --ignored 2>/dev/null || true)"
ls -1 runs 2>/dev/null | sort >"$tmp/runs.before" || true
log "running the README line: $line"
t0=$SECONDS
in_bg timeout 1800 bash -c "$line" || fail "the README's docker line (exit $?)"
log "the README line took $((SECONDS - t0)) s"
new="$(ls -1 runs | sort | comm -13 "$tmp/runs.before" -)"
[ -n "$new" ] && [ "$(printf '%s\n' "$new" | wc -l)" -eq 1 ] \
  || fail "expected one new run folder in ./runs, found: ${new:-none}"
run_dir="$new"
log "run folder: runs/$run_dir"

commit="$(git rev-parse HEAD 2>/dev/null || true)"
check_run_folder "$repo/runs/$run_dir" "$(id -u)" "$(id -g)" "$commit"
rm -rf "${repo:?}/runs/$run_dir"
after_status="$(git status --porcelain --ignored 2>/dev/null || true)"
[ "$before_status" = "$after_status" ] || fail "the repository changed: $after_status"
log "OK: image built, the README line ran as uid $(id -u), the run folder is complete"

# ---- the same line as another user, in a clone without ./runs ---------------------------------
# (the line's --user and mkdir: before them a root clone, any uid but the image's 1000 or a
# missing ./runs ended in "Permission denied"); a uid that is neither root nor the image's user
if [ -n "$commit" ] && command -v setpriv >/dev/null; then
  other=4321
  chmod 711 "$tmp"
  chown "$other:$other" "$tmp/docker.sock"
  git clone -q "$repo" "$tmp/clone" && git -C "$tmp/clone" checkout -q "$commit" \
    || fail "git clone of the repository"
  rm -rf "$tmp/clone/runs"
  mkdir -p "$tmp/home"
  chown -R "$other:$other" "$tmp/clone" "$tmp/home"
  log "running the README line as uid $other in a clone without ./runs"
  t0=$SECONDS
  in_bg env -C "$tmp/clone" timeout 1800 setpriv --reuid "$other" --regid "$other" \
    --clear-groups env HOME="$tmp/home" DOCKER_CONFIG="$tmp/home/.docker" bash -c "$line" \
    || fail "the README's docker line as uid $other (exit $?)"
  log "the README line took $((SECONDS - t0)) s"
  other_run="$(ls -1 "$tmp/clone/runs")"
  [ -n "$other_run" ] && [ "$(printf '%s\n' "$other_run" | wc -l)" -eq 1 ] \
    || fail "expected one run folder in the clone's ./runs, found: ${other_run:-none}"
  check_run_folder "$tmp/clone/runs/$other_run" "$other" "$other" "$commit"
  log "OK: the README line ran as uid $other"
fi
