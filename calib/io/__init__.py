"""Every file format OLUC reads or writes (reader beside writer), and the safe-output machinery."""
