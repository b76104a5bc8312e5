from treeloc.cli import main

raise SystemExit(main())
