"""The labelling page and the admin dashboard (issue 6), served by the service."""
