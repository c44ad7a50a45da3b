"""The dashboard's routers, one per resource: studies (with their analysis), runs, and the HTML pages."""
