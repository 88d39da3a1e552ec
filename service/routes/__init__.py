"""One router per resource: jobs, and the pages and figures of the service."""
