"""The hostile-client and careless-operator suite (issue 10): each attack reproduced, the defence asserted."""
