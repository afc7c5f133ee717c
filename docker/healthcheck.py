"""Container health check: exit 0 when GET /readyz answers 200 (model loaded and warmed).

Used by docker/Dockerfile's HEALTHCHECK (stdlib only: the slim image has no curl).
Reads MMRNET_PORT (default 8000); MMRNET_HEALTHCHECK_URL overrides the whole URL.
"""

from __future__ import annotations

import os
import sys
import urllib.error
import urllib.request


def main() -> int:
    port = os.environ.get("MMRNET_PORT", "8000")
    url = os.environ.get("MMRNET_HEALTHCHECK_URL", f"http://127.0.0.1:{port}/readyz")
    try:
        with urllib.request.urlopen(url, timeout=4) as response:
            ok = response.status == 200
    except (urllib.error.URLError, OSError) as exc:
        print(f"healthcheck: {url}: {exc}", file=sys.stderr)
        return 1
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
