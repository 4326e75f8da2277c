# A TCP server on the autopilot side (e.g. mavlink-router's TCP port 5760).
#   companion fly --link tcp_sitl
link:
  url: "tcpout://127.0.0.1:5760"
