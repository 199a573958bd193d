"""Container health check (Docker HEALTHCHECK, compose): exit 0 when GET /readyz answers 200, else 1.
Standard library only, so it runs in any image with Python."""

import os
import sys
import urllib.error
import urllib.request


def main() -> int:
    port = os.environ.get("FOREWARN_PORT", "8000")
    url = os.environ.get("FOREWARN_HEALTHCHECK_URL") or f"http://127.0.0.1:{port}/readyz"
    try:
        with urllib.request.urlopen(url, timeout=float(os.environ.get("FOREWARN_HEALTHCHECK_TIMEOUT_S", "4"))) as r:
            return 0 if r.status == 200 else 1
    except (urllib.error.URLError, OSError, ValueError) as e:  # 503 while loading arrives as an HTTPError
        print(f"not ready: {url}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
