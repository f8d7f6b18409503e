"""The project's ASN.1 modules (ETSI CPM and the parts of the ETSI ITS CDD they use)."""
