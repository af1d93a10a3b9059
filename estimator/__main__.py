from estimator.app.cli import main

raise SystemExit(main())
