"""One module per `forcewatch` verb; each defines `register(app: typer.Typer) -> None`."""
