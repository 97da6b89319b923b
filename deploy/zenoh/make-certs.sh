#!/usr/bin/env bash
# Make a test CA and certificates for Firefleet's Zenoh router (TLS) and, for mTLS, its
# clients. Test material only: for a real fleet use your organisation's CA.
#
#   deploy/zenoh/make-certs.sh DIR [ROUTER_HOST ...] [-- CLIENT_NAME ...]
#
# DIR gets ca.pem/ca.key, router.pem/router.key (subjectAltName: localhost, 127.0.0.1 and every
# ROUTER_HOST; a name with only digits and dots is an IP), and NAME.pem/NAME.key per client
# (CN = NAME, e.g. gs1 d1 sw1: the Zenoh user names, so an ACL subject can require both).
# Keys are written 0600. Never commit DIR (.gitignore has *.key, *.pem under deploy/zenoh).
set -euo pipefail
if [[ $# -lt 1 || "$1" == -h || "$1" == --help ]]; then
  sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'; exit 2
fi
dir=$1; shift
hosts=(); clients=()
while [[ $# -gt 0 && "$1" != -- ]]; do hosts+=("$1"); shift; done
[[ $# -gt 0 ]] && shift
clients=("$@")
mkdir -p "$dir"; umask 077
days=${FIREFLEET_CERT_DAYS:-30}
san="DNS:localhost,IP:127.0.0.1"
for h in "${hosts[@]}"; do
  if [[ "$h" =~ ^[0-9.]+$ ]]; then san+=",IP:$h"; else san+=",DNS:$h"; fi
done
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days "$days" \
  -subj "/CN=firefleet-test-ca" -keyout "$dir/ca.key" -out "$dir/ca.pem" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
issue() {  # name cn san extendedKeyUsage
  local ext; ext=$(mktemp)
  printf 'basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\nextendedKeyUsage=%s\n' "$4" > "$ext"
  [[ -n "$3" ]] && printf 'subjectAltName=%s\n' "$3" >> "$ext"
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$2" \
    -keyout "$dir/$1.key" -out "$dir/$1.csr" 2>/dev/null
  openssl x509 -req -in "$dir/$1.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial \
    -days "$days" -extfile "$ext" -out "$dir/$1.pem" 2>/dev/null
  rm -f "$dir/$1.csr" "$ext"
}
issue router "${hosts[0]:-localhost}" "$san" serverAuth
for c in "${clients[@]}"; do issue "$c" "$c" "DNS:$c" clientAuth; done
rm -f "$dir/ca.srl"
chmod 600 "$dir"/*.key; chmod 644 "$dir"/*.pem
echo "wrote $(ls "$dir" | tr '\n' ' ')into $dir"
