"""``python -m gateway`` runs the ``mocap-gateway`` command line."""

from gateway.cli import main

raise SystemExit(main())
