"""File plumbing shared by decadqn_core and services, depending on neither: files replaced
whole, temporary files opened exclusively, and per-user private directories."""
