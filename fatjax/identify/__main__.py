from fatjax.identify.cli import main

raise SystemExit(main())
