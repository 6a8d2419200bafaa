from abot.cli import main

raise SystemExit(main())
