#!/usr/bin/env python3
"""An MJPEG camera on loopback, from Python's standard library: serves GET /stream.mjpg as
multipart/x-mixed-replace, cycling through the JPEG files given (made by GStreamer's jpegenc
in the test) at --fps, for --duration seconds, then ends the stream.

    mjpeg_server.py --port P --fps 15 --duration 3 [--no-length] A.jpg B.jpg ...

Prints the port it listens on once it does (--port 0: a free one, so nothing can take it
between the choice and the bind).

--no-length leaves out each part's Content-Length (some cameras do), so the client must find
the next boundary itself.
"""

import argparse
import http.server
import time

ap = argparse.ArgumentParser()
ap.add_argument("--port", type=int, required=True)
ap.add_argument("--fps", type=float, default=15.0)
ap.add_argument("--duration", type=float, default=3.0)
ap.add_argument("--no-length", action="store_true")
ap.add_argument("frames", nargs="+")
args = ap.parse_args()
jpegs = [open(f, "rb").read() for f in args.frames]


class Stream(http.server.BaseHTTPRequestHandler):
    def do_GET(self):
        if self.path != "/stream.mjpg":
            self.send_error(404)
            return
        self.send_response(200)
        self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
        self.end_headers()
        t0, i = time.monotonic(), 0
        while time.monotonic() - t0 < args.duration:
            jpg = jpegs[i % len(jpegs)]
            head = b"--frame\r\nContent-Type: image/jpeg\r\n"
            if not args.no_length:
                head += b"Content-Length: %d\r\n" % len(jpg)
            self.wfile.write(head + b"\r\n" + jpg + b"\r\n")
            self.wfile.flush()
            i += 1
            time.sleep(1.0 / args.fps)
        self.wfile.write(b"--frame--\r\n")

    def log_message(self, *a):
        pass


srv = http.server.HTTPServer(("127.0.0.1", args.port), Stream)
print(srv.server_address[1], flush=True)
srv.timeout = args.duration + 5
srv.handle_request()  # one client, then exit
