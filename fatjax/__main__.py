"""`python -m fatjax ...`: the same as the `fatjax` command."""

from fatjax.cli import main

raise SystemExit(main())
