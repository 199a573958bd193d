"""The `forewarn` command line: the one package that may import every layer (models, training, sim,
service) to offer them as subcommands; nothing else imports it."""
