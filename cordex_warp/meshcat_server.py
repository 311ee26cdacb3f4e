"""meshcat's ZMQ/web server, bound to one address.

meshcat's own server listens on every interface whatever host it prints; this runs it with its
web server bound to ``--host`` (127.0.0.1 by default) and prints ``zmq_url=`` / ``web_url=`` like
meshcat's. Used by :meth:`cordex_warp.viewer.SceneView.show_live`.

    python -m cordex_warp.meshcat_server --host 127.0.0.1 [--port 7000]
"""

from __future__ import annotations

import argparse


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=None)
    args = ap.parse_args(argv)
    import tornado.web

    original = tornado.web.Application.listen

    def listen(self, port, address="", **kwargs):
        return original(self, port, address=args.host, **kwargs)

    tornado.web.Application.listen = listen
    from meshcat.servers.zmqserver import ZMQWebSocketBridge

    bridge = ZMQWebSocketBridge(host=args.host, port=args.port)
    print(f"zmq_url={bridge.zmq_url}", flush=True)
    print(f"web_url={bridge.web_url}", flush=True)
    try:
        bridge.run()
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
