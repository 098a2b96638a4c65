#!/usr/bin/env bash
# Three "hosts" on this machine as network namespaces, joined by veth links (as root; needs iproute2):
#
#   <p>h2 10.77.12.2 ---- 10.77.12.1 <p>h1 10.77.13.1 ---- 10.77.13.3 <p>h3
#
# h1 is the world host (router, world, coordinator); h2 and h3 are agent hosts (a router each, agents
# as its clients). The addresses exist only inside these namespaces. Usage:
#   deploy/netns.sh up   [PREFIX]          make the namespaces and links (PREFIX default qrts, <= 6 chars)
#   deploy/netns.sh link [PREFIX] 12|13 down|up   cut or restore the h1-h2 / h1-h3 link (a real partition)
#   deploy/netns.sh down [PREFIX]          delete the namespaces (and with them the veths)
#   ip netns exec qrtsh2 python -m qrts_swarm agent ...   run a command on a host
set -euo pipefail

cmd=${1:-}
prefix=${2:-qrts}
[[ ${#prefix} -le 6 && $prefix =~ ^[a-z0-9]+$ ]] || { echo "netns.sh: PREFIX $prefix: use 1-6 of a-z 0-9" >&2; exit 2; }
command -v ip >/dev/null || { echo "netns.sh: the ip command is missing: apt-get install -y iproute2" >&2; exit 2; }

up() {
  for h in h1 h2 h3; do
    ip netns add "${prefix}${h}"
    ip -n "${prefix}${h}" link set lo up  # agents reach their router on 127.0.0.1 inside the host
  done
  for pair in 12 13; do
    far=h${pair:1:1}
    ip link add "${prefix}${pair}a" netns "${prefix}h1" type veth peer name "${prefix}${pair}b" netns "${prefix}${far}"
    ip -n "${prefix}h1" addr add "10.77.${pair}.1/24" dev "${prefix}${pair}a"
    ip -n "${prefix}${far}" addr add "10.77.${pair}.${pair:1:1}/24" dev "${prefix}${pair}b"
    ip -n "${prefix}h1" link set "${prefix}${pair}a" up
    ip -n "${prefix}${far}" link set "${prefix}${pair}b" up
  done
}

down() {
  for h in h1 h2 h3; do
    ip netns delete "${prefix}${h}" 2>/dev/null || true
  done
}

case "$cmd" in
  up) up ;;
  down) down ;;
  link)
    pair=${3:-}; state=${4:-}
    [[ $pair == 12 || $pair == 13 ]] && [[ $state == up || $state == down ]] \
      || { echo "netns.sh link PREFIX 12|13 down|up" >&2; exit 2; }
    ip -n "${prefix}h1" link set "${prefix}${pair}a" "$state" ;;
  *) echo "usage: netns.sh up|down [PREFIX] | link PREFIX 12|13 down|up" >&2; exit 2 ;;
esac
