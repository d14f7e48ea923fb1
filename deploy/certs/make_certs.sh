#!/usr/bin/env bash
# A lab's certificates for Zenoh's TLS with mutual authentication (mTLS), made with openssl.
#
#   deploy/certs/make_certs.sh OUT -r ROUTER_HOST [-r …] -s STATION_ID [-s …] -d DEVICE_ID [-d …]
#
# OUT/ca.pem, ca.key        the lab's CA (keep ca.key offline once the lab is set up)
# OUT/router.pem, .key      the router: subjectAltName = every -r host (DNS name or IP address)
# OUT/<station>.pem, .key   one per ground station, CN = its station id
# OUT/<device>.pem, .key    one per device, CN = its device id
#
# The router's access control keys on these common names (negdamp deploy writes the rules).
# rustls, which Zenoh uses, needs: a subjectAltName on the server certificate naming the host the
# clients connect to, CA:FALSE on leaves, and extendedKeyUsage serverAuth (router) / clientAuth.
# Keys are EC P-256. Re-running adds missing certificates and keeps existing ones (and the CA).
set -euo pipefail
usage() { echo "usage: $0 OUT -r ROUTER_HOST [-r …] [-s STATION_ID …] [-d DEVICE_ID …]" >&2; exit 2; }
[ $# -ge 1 ] || usage
OUT=$1; shift
ROUTER_HOSTS=(); NAMES=()
while getopts "r:s:d:" opt; do
    case $opt in
        r) ROUTER_HOSTS+=("$OPTARG") ;;
        s|d) [[ $OPTARG =~ ^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$ ]] || { echo "$0: bad id: $OPTARG" >&2; exit 2; }
             NAMES+=("$OPTARG") ;;
        *) usage ;;
    esac
done
[ ${#ROUTER_HOSTS[@]} -ge 1 ] || usage
DAYS=${DAYS:-825}
mkdir -p "$OUT"; cd "$OUT"
umask 077

key() { [ -f "$1" ] || openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

ca() {
    [ -f ca.pem ] && return
    key ca.key
    cat > ca.cnf <<X
[req]
distinguished_name = dn
prompt = no
[dn]
CN = negdamp lab CA
O = negdamp
[ext]
basicConstraints = critical, CA:TRUE
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
X
    openssl req -x509 -new -key ca.key -sha256 -days "$DAYS" -config ca.cnf -extensions ext -out ca.pem
    rm -f ca.cnf
}

leaf() {  # name eku san
    [ -f "$1.pem" ] && return
    key "$1.key"
    cat > "$1.cnf" <<X
[req]
distinguished_name = dn
prompt = no
[dn]
CN = $1
O = negdamp
[ext]
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = $2
subjectAltName = $3
subjectKeyIdentifier = hash
authorityKeyIdentifier = keyid, issuer
X
    openssl req -new -key "$1.key" -config "$1.cnf" -out "$1.csr"
    openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days "$DAYS" \
        -sha256 -extfile "$1.cnf" -extensions ext -out "$1.pem" 2>/dev/null
    rm -f "$1.csr" "$1.cnf"
    openssl verify -CAfile ca.pem "$1.pem" >/dev/null
}

ca
san=""
for h in "${ROUTER_HOSTS[@]}"; do
    if [[ $h =~ ^[0-9.]+$ || $h == *:* ]]; then san+="IP:$h,"; else san+="DNS:$h,"; fi
done
leaf router "serverAuth, clientAuth" "${san%,}"
for n in "${NAMES[@]}"; do
    leaf "$n" clientAuth "DNS:$n"
done
rm -f ca.srl
chmod 644 ./*.pem
echo "certificates in $OUT: ca, router (${ROUTER_HOSTS[*]})${NAMES[*]:+, ${NAMES[*]}}"
